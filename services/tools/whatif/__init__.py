"""What-if dosing queries: the one handler, driven by planned traffic on a copy of the state.

SPEC §5 "One handler, three drivers": a what-if restores a copy of the live state from its
exact snapshot (``restore_handler``) and feeds that copy's ``TwinHandler`` the
``PassageEvent``s of a horizon, each preceded by the ``DispenseEvent``s the lubricators'
settings give it (``twin.controllers.controller_dispenses``) — the same events, in the same
order, a live twin would receive if the lubricators did what they are set to do. The live
twin is never touched.

- **Baseline**: the lubricators' current settings. **Scenario**: the same with the request's
  overrides applied to ``model.settings`` of the copy.
- **Horizon start**: the twin's watermark (event time of the newest event). An empty twin
  (watermark 0) starts at the next service day of the line: local midnight, in the line's
  time zone, of the day after today (wall clock).
- **Horizons**: the next N passages of the line's traffic pattern (all tracks, by exit time),
  every passage entering in the next H hours, or an explicit list of passages timed from the
  start. Event and train ids get a ``whatif`` prefix so they never meet the live ids.
- **Tracks are independent**: a track's events change only its rails and its lubricators, so
  every track runs on its own copy, with only its passages. The scenario re-runs only the
  tracks where an override changes a lubricator's settings and reuses the baseline for the
  others. The baseline of a track is cached per (state sequence number, horizon).
  (The one coupling between tracks is the watermark: a dispense left pending in the live
  state expires on the first event of its own track after its wait, instead of on the first
  event of any track. Generated traffic leaves nothing pending.)
- **Bounds**: at most ``max_passages`` passages per request (refused before any work) and a
  time budget checked between passages.

Per curve (over its outer rail; SPEC §3, §4, ``twin.summary``): lubricated length and
min/mean/max published mu at the end of the horizon and their means over its passages;
grease dispensed by the lubricators standing in the curve; grease consumed; friction energy
and the saving against dry; wear and the horizon's mean T-gamma/A wear index
``sum E / sum dx A`` over every flange contact of every passage, with its regime.
"""
