"""Where the API's twin lives: one adapter per place (``base.TwinSource`` says what they do).

- ``LocalSource``: a ``Daemon`` in this process (``local``);
- ``ZenohSource``: a daemon elsewhere, over Zenoh (``zenoh``);
- ``MemorySource``: handlers held in memory, no bus (``memory``; tests, notebooks).
"""
