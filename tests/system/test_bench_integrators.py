"""`amsitl bench integrators`: the reproduction's figures per integrator, and the step cost."""

from __future__ import annotations

import re

from deploy.cli import main


def test_bench_integrators_prints_the_table_and_the_step_costs(capsys) -> None:
    assert main(["bench", "integrators", "--duration", "0.2", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "| law | seed | peak RK4 [cm] | peak implicit [cm] | RMS RK4 [cm] |" in out
    row = r"^\| (adaptive|model_based|pid) \| 0 \| n/a \| n/a \| [\d.]+ \| [\d.]+ \| ([\d.]+) \|$"
    rows = re.findall(row, out, re.M)
    assert [law for law, _ in rows] == ["adaptive", "model_based", "pid"]
    assert all(float(diff) < 5.0 for _, diff in rows)  # 0.2 s from the hover: close
    costs = re.findall(r"plant step, (RK4|implicit): ([\d.]+) us per simulated ms", out)
    assert [c[0] for c in costs] == ["RK4", "implicit"] and all(float(c[1]) > 0 for c in costs)
