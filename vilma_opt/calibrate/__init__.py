"""Self-calibration: the device's geometry from the capture itself (issue 19).

- :mod:`~vilma_opt.calibrate.floor`: R0, R1, the zenith offset and the scan plane's tilt from
  the floor returns, jointly with per-window corrections to theta (Gauss-Newton, sigmas, what
  carried each parameter, refusals);
- :mod:`~vilma_opt.calibrate.turns`: a second, independent R0 from the distance rolled per
  turn (each full turn's cloud registered on the next).

The rounds of refine and floor fit, the calibrated configuration and ``vilma-opt calibrate``'s
folder are in :mod:`vilma_opt.run.calibrate`.
"""
