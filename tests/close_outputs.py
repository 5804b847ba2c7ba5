"""Compare result files of two runs whose float arithmetic may differ in its last bits.

Byte-identical output is a property of one machine and one configuration (the same run twice).
Across configurations that change the shapes handed to BLAS (column blocks, worker processes,
thread counts) the kernels differ and so may a float32 score's last bit, which `%.9f` prints:
such runs must agree on every row, index and status exactly and on every number within a
tolerance.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

RTOL = 1e-5
ATOL = 1e-6


def assert_csv_close(a: Path, b: Path, rtol: float = RTOL, atol: float = ATOL) -> None:
    """Same columns, same rows, same text in non-float columns; float columns within tolerance."""
    ta, tb = pd.read_csv(a, keep_default_na=False), pd.read_csv(b, keep_default_na=False)
    assert list(ta.columns) == list(tb.columns), f"{a.name}: columns differ"
    assert len(ta) == len(tb), f"{a.name}: {len(ta)} rows against {len(tb)}"
    for col in ta.columns:
        x, y = ta[col], tb[col]
        if x.dtype.kind == "f" or y.dtype.kind == "f":
            np.testing.assert_allclose(
                pd.to_numeric(x), pd.to_numeric(y), rtol=rtol, atol=atol, err_msg=f"{a.name}: {col}"
            )
        else:
            assert x.tolist() == y.tolist(), f"{a.name}: column {col} differs"


def assert_json_close(a: Any, b: Any, rtol: float = RTOL, atol: float = ATOL, where: str = "") -> None:
    """Equal JSON values (paths or loaded values), floats within tolerance."""
    if isinstance(a, Path):
        a, b = json.loads(a.read_text()), json.loads(b.read_text())
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys differ"
        for k in a:
            assert_json_close(a[k], b[k], rtol, atol, f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{where}: lengths differ"
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            assert_json_close(u, v, rtol, atol, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert isinstance(b, int | float) and not isinstance(b, bool), f"{where}: {a!r} against {b!r}"
        assert math.isclose(a, b, rel_tol=rtol, abs_tol=atol), f"{where}: {a!r} against {b!r}"
    else:
        assert a == b, f"{where}: {a!r} against {b!r}"


def assert_results_close(a: Path, b: Path, names: tuple[str, ...]) -> None:
    """Each named file of results folder `a` agrees with `b`'s (CSV and JSON by value)."""
    for name in names:
        if name.endswith(".csv"):
            assert_csv_close(a / name, b / name)
        elif name.endswith(".json"):
            assert_json_close(a / name, b / name, where=name)
        else:
            raise ValueError(f"no comparison for {name}")


def assert_g2o_close(a: Path, b: Path, atol: float = 1e-5) -> None:
    """The same vertices, edges and fixed ids; poses and information within tolerance."""
    from sgpr_logs.writers.g2o import read_g2o

    ga, gb = read_g2o(a), read_g2o(b)
    assert ga.vertices.keys() == gb.vertices.keys() and ga.fixed == gb.fixed, a.name
    for k, T in ga.vertices.items():
        np.testing.assert_allclose(T, gb.vertices[k], atol=atol, err_msg=f"{a.name}: vertex {k}")
    assert [(i, j) for i, j, _, _ in ga.edges] == [(i, j) for i, j, _, _ in gb.edges], a.name
    for (i, j, T, info), (_, _, U, jnfo) in zip(ga.edges, gb.edges, strict=True):
        np.testing.assert_allclose(T, U, atol=atol, err_msg=f"{a.name}: edge {i}-{j}")
        np.testing.assert_allclose(info, jnfo, rtol=RTOL, err_msg=f"{a.name}: edge {i}-{j}")
