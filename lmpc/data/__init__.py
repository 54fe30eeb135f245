"""Dynamometer data sets: the schema and its validating loader (:mod:`lmpc.data.schema`).

Generation from the plant and the merge rule live in sibling modules of this package.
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
