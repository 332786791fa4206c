"""`armctl workspace`: the grid's verdicts are what `armctl ik` (move's plan and checks) says of those points.

`armctl workspace --arm ARM --step 0.02 --json` prints one object; for a point of each verdict, picked
well inside its region of the grid, `armctl ik X Y Z --arm ARM` (the same checks as `move`, its own longer
search) agrees: reachable -> exit 0; refused -> exit 1 "refusing"; unreachable -> exit 1 "out of reach".
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from benchmarks.armctl_cli import run_armctl

ARMS = ["so101", "koch"]


def _inner(status: np.ndarray, code: int) -> list[tuple[int, int]]:
    """Cells of ``code`` whose eight neighbours have it too (not on a region's edge), deepest first."""
    same = status == code
    inner = same.copy()
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            inner[1:-1, 1:-1] &= same[1 + dv : status.shape[0] - 1 + dv, 1 + du : status.shape[1] - 1 + du]
    inner[0, :] = inner[-1, :] = inner[:, 0] = inner[:, -1] = False
    cells = list(zip(*np.nonzero(inner)))
    # deepest: the most cells of the same code within two cells
    def depth(c: tuple[int, int]) -> int:
        v, u = c
        return int(same[max(0, v - 2) : v + 3, max(0, u - 2) : u + 3].sum())

    return sorted(cells, key=depth, reverse=True)


@pytest.mark.parametrize("arm", ARMS)
def test_workspace_verdicts_match_what_ik_says(arm: str, tmp_path: Path) -> None:
    none = tmp_path / "none.toml"
    none.touch()
    r = run_armctl("workspace", "--arm", arm, "--step", "0.02", "--json", config=none)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)  # exactly one object
    side = next(s for s in data["slices"] if s["name"] == "side")
    status = np.array(side["status"])
    u, v = np.array(side["u"]), np.array(side["v"])
    counts = side["counts"]
    assert counts["reachable"] > 50 and counts["unreachable"] > 50, counts
    assert sum(counts.values()) == status.size
    # beyond the arm's length nothing is reachable
    far = np.hypot(*np.meshgrid(u, v)) > 0.6
    assert np.all(status[far] == 0)
    want = {2: (0, None), 0: (1, "out of reach")}
    if counts["refused"] >= 9:
        want[1] = (1, "refusing")
    for code, (exit_code, words) in want.items():
        cells = _inner(status, code)
        if code == 0:  # an unreachable point within the arm's length (not the empty corners)
            cells = [c for c in cells if np.hypot(u[c[1]], v[c[0]]) < 0.9 * max(np.hypot(u, 0).max(), 0.3)]
        assert cells, f"no inner cell with status {code}"
        vi, ui = cells[0]
        x, z = f"{u[ui]:.4f}", f"{v[vi]:.4f}"
        res = run_armctl("ik", x, f"{side['level']:.4f}", z, "--arm", arm, config=none)
        assert res.returncode == exit_code, (code, x, z, res.stdout, res.stderr)
        if words:
            assert words in res.stderr, res.stderr


def test_workspace_bad_step_is_one_line_and_exit_2(tmp_path: Path) -> None:
    none = tmp_path / "none.toml"
    none.touch()
    r = run_armctl("workspace", "--step", "0", config=none)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--step" in r.stderr, r.stderr
    r = run_armctl("workspace", "--scene", "cube", config=none)  # its checks would not see the cube: said, not ignored
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--scene" in r.stderr, r.stderr


def test_workspace_plot_is_a_picture(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    none = tmp_path / "none.toml"
    none.touch()
    out = tmp_path / "ws.png"
    r = run_armctl("workspace", "--arm", "koch", "--step", "0.03", "--axis", "0", "0", "-1", "--plot", str(out), config=none)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
