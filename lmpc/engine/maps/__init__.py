"""Data files of the baseline calibration and the engine envelope (``calibration.npz`` + ``calibration.json``).

``make_maps.py`` regenerates them: ``python -m lmpc.engine.maps.make_maps``.
"""
