"""One router per resource: service health, metrics, lines, state, lubricators, what-if."""
