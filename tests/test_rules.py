"""docs/RULES.md names, for each rule, the one function that holds it: every name exists."""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
NAME = re.compile(r"`((?:trainer|service)\.[A-Za-z_][\w.]*)`")


def _resolve(dotted: str) -> Any:
    """The object a dotted name stands for: the longest importable module, then attributes."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


def test_every_function_the_rules_page_names_exists() -> None:
    names = sorted(set(NAME.findall((ROOT / "docs" / "RULES.md").read_text())))
    assert len(names) > 40  # the page lists the rules, not a handful
    missing = []
    for name in names:
        try:
            _resolve(name)
        except (ImportError, AttributeError) as e:
            missing.append(f"{name}: {e}")
    assert missing == [], "docs/RULES.md names what the code no longer has:\n" + "\n".join(missing)


def test_a_stale_name_is_caught() -> None:
    with pytest.raises(AttributeError):
        _resolve("trainer.estimator.mask_from_safety")  # deleted: a second spelling of eq. 15
