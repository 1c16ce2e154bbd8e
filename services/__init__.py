"""The programs around the twin, one package per layer (docs/architecture.md).

From the bottom: ``core`` (the pure event-time core), ``bus`` (the Zenoh protocol), ``log``
(MCAP day logs), ``daemon`` (the live twin and its journal), ``tools`` (simulate, traffic days,
replay, what-if, recorder), ``api`` (REST, SSE, the live page), ``cli`` (the ``lubtwin``
command). A layer imports only the layers below it.
"""
