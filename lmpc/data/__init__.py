"""Dynamometer data sets: the schema and its validating loader (:mod:`lmpc.data.schema`).

Generation from the plant lives in the package :mod:`lmpc.data.generate` (one module per generator), the
merge rule in :mod:`lmpc.data.merge` and the time alignment in :mod:`lmpc.data.align`.
"""

from __future__ import annotations

from .schema import (
    FNN_INPUTS,
    FNN_OUTPUTS,
    KINDS,
    RNN_INPUTS,
    RNN_STATES,
    SCHEMA,
    Column,
    load_dyno,
    required_columns,
    save_dyno,
    validate_dyno,
)

__all__ = [
    "FNN_INPUTS",
    "FNN_OUTPUTS",
    "KINDS",
    "RNN_INPUTS",
    "RNN_STATES",
    "SCHEMA",
    "Column",
    "load_dyno",
    "required_columns",
    "save_dyno",
    "validate_dyno",
]
