"""The offline simulator: seed 000's scenarios on any line (``lubtwin simulate``).

Seed 000 §3 runs five passages of one train over a track with every lubrication point
active on every passage ("all"), and again with only the first train lubricated ("first").
Here the same runs on every track of a line, in its running direction:

- passages: ``--trains`` N per track, of the first consist of the traffic run on that track
  (or ``--consist``), entering a fixed reference day's first service period, spaced by the
  shortest headway of the traffic pattern (plus the run's offset) — monotone, plausible
  times; the physics does not depend on them;
- grease: the dispenses the lubricators' controllers generate for each passage
  (``twin.controllers.controller_dispenses``; SPEC §5 "Where lubricant comes from") — on every
  passage (``all``) or only on the first passage of each track (``first``). A controller
  that fires every N-th train (the demo line's pulses, "2×3") fires on the N-th passage
  only, so ``first`` gives no grease there unless N = 1;
- outputs, in the output folder: ``result.npz`` (per-segment records), ``summary.json``
  (per passage: lubricator zones, curves, mass balance; ``twin.summary``) and PNG figures in
  the style of seed 000's Figures 4-7 (``services.tools.figures``).

Modules: ``plan`` (passages and dispenses of a scenario), ``run`` (the twin driven through
them, per-segment records), ``outputs`` (result.npz, summary.json, figures). Library
functions log; the command line (``services.cli.simulate``) prints the report.
"""
