"""Synthetic data with known truths, for the tests and the benchmarks (like ``numpy.testing``).

* :mod:`~vilma_opt.testing.analytic`: exact ray-plane captures of a box corridor, independent of
  the simulator (the cross-check of its habits);
* :mod:`~vilma_opt.testing.compare_scene`: a small car park sampled with numpy, for ``compare``;
* :mod:`~vilma_opt.testing.simulated`: small simulator configurations and simulated scenes;
* :mod:`~vilma_opt.testing.random_data`: random captures and clouds on the documented layout;
* :mod:`~vilma_opt.testing.theta`: theta's error against a truth, up to whole turns;
* :mod:`~vilma_opt.testing.bag_messages` and :mod:`~vilma_opt.testing.e57_raw`: files written the
  way other tools write them, without the package's own writers.

Nothing in the library imports this package; each module is imported where it is used, so the
simulator, rosbags or libE57 load only for the tests that need them.
"""
