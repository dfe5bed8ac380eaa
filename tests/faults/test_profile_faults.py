"""``wajepa profile``: bad projection options and overrides are named before anything is measured."""

from __future__ import annotations

import pytest

ROWS = {
    ("--mfu", "0"): "--mfu must be in (0, 1]",
    ("--mfu", "-1"): "--mfu must be in (0, 1]",
    ("--memory-gb", "0"): "--memory-gb must be a positive number",
    ("--projection-peak-tflops", "nan"): "--projection-peak-tflops must be a positive number",
    ("predictor_width=abc",): "predictor_width='abc': expected int",
    ("no_such_field=1",): "no_such_field=1: no such WAJEPAAgentConfig field",
}


@pytest.mark.parametrize("argv", sorted(ROWS))
def test_profile_names_a_bad_argument_before_measuring(argv, run_wajepa):
    code, out, err = run_wajepa("profile", "--tiny", *argv)
    assert code == 2 and ROWS[argv] in err and "Traceback" not in err, err
    assert "FLOPs" not in out  # nothing was measured
