"""The main job, as a user first runs it."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_plan_cube_plans_model_and_random_on_the_same_pairs_and_draws_them(tmp_path):
    out = tmp_path / "plan.png"
    run = subprocess.run([sys.executable, str(ROOT / "examples" / "plan_cube.py"), "--pairs", "2",
                          "--workers", "2", "--out", str(out)], capture_output=True, text=True, timeout=900,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.splitlines()
    assert sum(line.startswith("pair ") for line in lines) == 2
    assert any("on the same pairs" in line for line in lines) and out.stat().st_size > 10_000


def test_the_paired_sign_test_of_the_main_job():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from plan_cube import sign_test
    finally:
        sys.path.pop(0)
    assert sign_test(0, 0) == 1.0 and sign_test(3, 3) == 1.0
    assert sign_test(5, 0) == pytest.approx(2 / 32)  # five coin flips all one way, two-sided
    assert sign_test(8, 1) == pytest.approx(2 * 10 / 512)
