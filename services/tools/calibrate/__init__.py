"""``lubtwin calibrate``: fit a line's model parameters to field readings, with an uncertainty.

Issue 13 item 3. Which parameters and the scaled space: ``space``; the readings file:
``readings``; the twin's prediction of every reading under a parameter set, replayed through
the one handler: ``problem``; runs in parallel worker processes: ``pool``; the robust fit and
the uncertainty from the Jacobian: ``fit``; residual figures: ``stats``; what is written:
``outputs``; the whole run: ``run``. docs/model.md "Calibration" states the method.
"""
