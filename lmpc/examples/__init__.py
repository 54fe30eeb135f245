"""Worked examples of lmpc on systems other than the diesel engine (top floor: they only use the public API).

``lmpc.examples.cstr``
    An exothermic continuous stirred-tank reactor (the Seborg benchmark) controlled by
    :class:`lmpc.LinearizedMPC` and :class:`lmpc.NMPC` from one :class:`lmpc.OCP`.
"""
