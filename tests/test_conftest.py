"""What tests/conftest.py promises of the run itself (not of a fixture)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_collector_is_on_for_the_tests_even_where_the_conftest_loads_late(
        tmp_path: Path) -> None:
    # conftest.py turns the cyclic collector off as it is imported, for the collection.
    # pytest imports it before collecting only where it is an initial conftest (a path
    # given, or a test* folder of the starting one); run from above the project, it is
    # imported while the collection runs, after the collection hook that turned the
    # collector on again had been called, and every test then ran with it off.
    suite = tmp_path / "project" / "suite"
    suite.mkdir(parents=True)
    shutil.copy(ROOT / "tests" / "conftest.py", suite / "conftest.py")
    (suite / "test_probe.py").write_text(
        "import gc\n\n\ndef test_on():\n    assert gc.isenabled()\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONDONTWRITEBYTECODE="1")
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "--disable-plugin-autoload"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and "1 passed" in run.stdout, run.stdout + run.stderr
