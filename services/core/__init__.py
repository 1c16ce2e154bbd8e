"""The pure event-time core: one handler, state + event -> state + outputs; no IO, no clock."""
