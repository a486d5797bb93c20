"""The one TOML -> typed dataclass loader (lifcore.typed_toml) that the edge and training configs share."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from lifcore.errors import LifError
from lifcore.typed_toml import ALLOW_NONFINITE, build, load_typed


class DemoError(LifError, ValueError):
    pass


@dataclass(frozen=True)
class Inner:
    size_m: float = 1.0
    names: tuple[str, ...] = ()
    xy_m: tuple[float, float] = (0.0, 0.0)
    limit: float = field(default=math.inf, metadata={ALLOW_NONFINITE: True})

    def __post_init__(self) -> None:
        if self.size_m <= 0:
            raise ValueError(f"inner.size_m must be > 0, got {self.size_m}")


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    count: int = 1
    inner: Inner = field(default_factory=Inner)


def test_values_are_typed_with_ints_as_floats_and_lists_as_tuples():
    cfg = build(Outer, {"count": 3, "inner": {"size_m": 2, "names": ["a", "b"], "xy_m": [1, 2.5]}}, DemoError)
    assert cfg == Outer("x", 3, Inner(2.0, ("a", "b"), (1.0, 2.5)))
    assert isinstance(cfg.inner.size_m, float) and isinstance(cfg.inner.xy_m[0], float)


def test_nan_only_where_the_field_allows_it():
    assert math.isnan(build(Outer, {"inner": {"limit": math.nan}}, DemoError).inner.limit)
    with pytest.raises(DemoError, match=r"inner\.size_m must be a finite number, got nan"):
        build(Outer, {"inner": {"size_m": math.nan}}, DemoError)
    with pytest.raises(DemoError, match=r"inner\.xy_m must be a list of 2 values"):
        build(Outer, {"inner": {"xy_m": [0.0, math.inf]}}, DemoError)


@pytest.mark.parametrize(("raw", "message"), [
    ({"nme": "y"}, r"unknown key\(s\) nme; allowed: name, count, inner"),
    ({"inner": {"sise_m": 1}}, r"unknown key\(s\) inner\.sise_m; \[inner\] has size_m, names"),
    ({"inner": 3}, r"inner must be a table \(\[inner\]\), got int"),
    ({"count": True}, r"count must be int, got bool True"),
    ({"count": 1.0}, r"count must be int, got float 1\.0"),
    ({"inner": {"names": "a"}}, r"inner\.names must be a list of strings, got str 'a'"),
    ({"inner": {"names": [1]}}, r"inner\.names must be a list of strings, got list \[1\]"),
    ({"inner": {"xy_m": [1.0]}}, r"inner\.xy_m must be a list of 2 values \(float, float\)"),
    ({"inner": {"size_m": -1}}, r"inner\.size_m must be > 0"),  # the dataclass's own check, as DemoError
])
def test_errors_name_the_dotted_key_in_the_callers_error_class(raw, message):
    with pytest.raises(DemoError, match=message):
        build(Outer, raw, DemoError)


def test_a_file_is_named_in_every_error(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('name = "n"\n[inner]\nnames = ["a"]\n', encoding="utf-8")
    assert load_typed(Outer, p, DemoError) == Outer("n", 1, Inner(names=("a",)))
    p.write_text("[inner]\nsize_m = 'big'\n", encoding="utf-8")
    with pytest.raises(DemoError, match=rf"^{p}: inner\.size_m must be float"):
        load_typed(Outer, p, DemoError)
    with pytest.raises(DemoError, match=r"config file not found: .*nope\.toml"):
        load_typed(Outer, tmp_path / "nope.toml", DemoError)
    p.write_text("[inner\n", encoding="utf-8")
    with pytest.raises(DemoError, match=rf"^{p}: invalid TOML"):
        load_typed(Outer, p, DemoError)
