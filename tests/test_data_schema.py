"""The dyno schema: round trips, and every error kind names file, row and column."""

import numpy as np
import pandas as pd
import pytest

from lmpc.data.schema import (
    FNN_INPUTS,
    FNN_OUTPUTS,
    RNN_INPUTS,
    load_dyno,
    save_dyno,
    schema_markdown,
    validate_dyno,
)
from lmpc.errors import DataError
from lmpc.training.synthetic import synthetic_dyno


@pytest.fixture(scope="module")
def table():
    return synthetic_dyno(n_transient=50, n_steady=10, seed=1)


@pytest.mark.parametrize("ext", [".csv", ".parquet"])
def test_round_trip(table, tmp_path, ext):
    path = save_dyno(table, tmp_path / f"dyno{ext}", require="all")
    back = load_dyno(path, require="all")
    assert list(back["kind"].unique()) == ["transient", "steady"]
    cols = ["time_s", *FNN_INPUTS, *FNN_OUTPUTS, *RNN_INPUTS]
    np.testing.assert_allclose(back[cols].to_numpy(float), table[cols].to_numpy(float), rtol=1e-9)


def _write(df, tmp_path, name="bad.csv"):
    path = tmp_path / name
    if name.endswith(".csv"):
        df.to_csv(path, index=False)
    else:
        df.to_parquet(path, index=False)
    return path


def test_missing_column_is_named(table, tmp_path):
    path = _write(table.drop(columns=["maf_kgh"]), tmp_path)
    with pytest.raises(DataError, match=r"bad\.csv.*missing column.*maf_kgh"):
        load_dyno(path)
    # not required for the RNN
    load_dyno(path, require="rnn")


@pytest.mark.parametrize("ext", [".csv", ".parquet"])
def test_nan_names_file_row_column(table, tmp_path, ext):
    df = table.copy()
    df.loc[7, "p_im_kpa"] = np.nan
    path = _write(df, tmp_path, "nan" + ext)
    with pytest.raises(DataError) as err:
        load_dyno(path)
    msg = str(err.value)
    assert "nan" + ext in msg and "row 7" in msg and "'p_im_kpa'" in msg
    if ext == ".csv":
        assert "line 9" in msg


def test_out_of_range_names_value_and_range(table, tmp_path):
    df = table.copy()
    df.loc[3, "p_im_kpa"] = 180000.0          # Pa instead of kPa
    with pytest.raises(DataError, match=r"row 3.*'p_im_kpa'.*180000.*\[30, 1000\] kPa"):
        load_dyno(_write(df, tmp_path))
    df = table.copy()
    df.loc[4, "chi_egr"] = 25.0               # percent instead of a fraction
    with pytest.raises(DataError, match=r"row 4.*'chi_egr'"):
        load_dyno(_write(df, tmp_path), require="rnn")


def test_non_numeric_and_bad_kind(table, tmp_path):
    df = table.copy().astype({"soot_pct": object})
    df.loc[2, "soot_pct"] = "n/a?"
    with pytest.raises(DataError, match=r"row 2.*'soot_pct'.*expected a number"):
        load_dyno(_write(df, tmp_path))
    df = table.copy()
    df.loc[5, "kind"] = "cruise"
    with pytest.raises(DataError, match=r"row 5.*'kind'.*cruise"):
        load_dyno(_write(df, tmp_path))


def test_duplicated_and_non_increasing_time(table, tmp_path):
    df = table.copy()
    df.loc[11, "time_s"] = df.loc[10, "time_s"]
    with pytest.raises(DataError, match=r"bad\.csv: row 11.*'time_s'.*duplicated.*row 10"):
        load_dyno(_write(df, tmp_path))
    df = table.copy()
    df.loc[20, "time_s"] = 0.5
    with pytest.raises(DataError, match=r"row 20.*'time_s'.*non-increasing"):
        load_dyno(_write(df, tmp_path))


def test_time_restarts_in_a_new_segment(table):
    a = table[table.kind == "transient"].copy()
    b = a.copy()
    a["segment"], b["segment"] = "run1", "run2"
    validate_dyno(pd.concat([a, b], ignore_index=True))   # time restarts at 0: allowed
    with pytest.raises(DataError, match="time_s"):
        validate_dyno(pd.concat([a, a], ignore_index=True))


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(DataError, match=r"\.xlsx"):
        load_dyno(tmp_path / "x.xlsx")
    with pytest.raises(DataError, match="no such data file"):
        load_dyno(tmp_path / "x.csv")


def test_docs_table_matches_schema():
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "data-format.md").read_text()
    for line in schema_markdown().splitlines()[2:]:
        assert line in doc
