"""Moving from Python (issue 13, section 5): ``armctl.controller.connect`` over ``armctl sim-bus`` for
both arms (SO-101: Feetech; Koch: Dynamixel), judged from the bus's physics.

- the moves reach what they are asked (the tip from the physics FK);
- torque is managed: on for a move, the arm held after the ``with`` block, off only on ``release()``;
- the session holds the port: another armctl on it is told it is busy (exit 3);
- errors are the command's, as exceptions, with nothing sent for a refused target.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.armctl_cli import TipFK, run_armctl
from armctl.controller import connect
from armctl.controller.arm import UnreachableError
from armctl.models.errors import LimitError
from armctl.sim.launch import start_bus

TARGETS = {"so101": (0.22, 0.05, 0.12), "koch": (0.13, 0.03, 0.07)}


@pytest.mark.parametrize("arm", ["so101", "koch"])
def test_connect_moves_saves_goes_and_holds_after_the_block(arm: str, tmp_path: Path) -> None:
    """``with connect(ARM, port=P, config=FILE) as a: a.move_to(T); a.save_pose("p1"); a.move_relative(...);
    a.go("p1"); a.where()``, then ``armctl where --port P`` while it is open (busy) and after."""
    fk = TipFK(arm)
    config = tmp_path / f"{arm}.toml"
    config.touch()
    with start_bus(arm) as bus:
        with connect(arm, port=bus.port, config=config) as a:
            r = a.move_to(TARGETS[arm])
            assert r.reached
            assert np.linalg.norm(fk(bus.q()) - TARGETS[arm]) < 0.002
            a.save_pose("p1")
            tip_saved = fk(bus.q())

            a.move_relative([0.0, 0.02, 0.02])
            assert np.linalg.norm(fk(bus.q()) - (tip_saved + [0.0, 0.02, 0.02])) < 0.002

            a.go("p1")
            assert np.linalg.norm(fk(bus.q()) - tip_saved) < 0.001
            w = a.where()
            assert np.linalg.norm(w.tip - fk(bus.q())) < 0.001

            busy = run_armctl("where", "--port", bus.port, "--arm", arm, config=config)
            assert busy.returncode == 3 and "busy" in busy.stderr, busy.stderr
        # the block has ended: the arm is held there, torque on
        q_end = bus.q()
        time.sleep(0.5)
        assert all(bus.truth()["torque_enabled"])
        assert np.linalg.norm(fk(bus.q()) - fk(q_end)) < 0.001
        listed = run_armctl("pose", "list", "--arm", arm, config=config)
        assert listed.returncode == 0 and "p1" in listed.stdout


def test_release_lets_go_and_refusals_send_nothing(tmp_path: Path) -> None:
    """``a.move_to([0.5, 0, 0.15])`` raises UnreachableError, ``a.move_joints([0] * 5)`` a ValueError naming
    the joints, ``a.move_joints([... 3.0 rad gripper])`` a LimitError: no goal on the wire; ``a.release()``
    turns torque off."""
    config = tmp_path / "so101.toml"
    config.touch()
    with start_bus("so101") as bus:
        with connect("so101", port=bus.port, config=config) as a:
            with pytest.raises(UnreachableError, match="out of reach"):
                a.move_to([0.5, 0.0, 0.15])
            with pytest.raises(ValueError, match="shoulder_pan shoulder_lift elbow_flex wrist_flex wrist_roll gripper"):
                a.move_joints([0.0] * 5)
            with pytest.raises(LimitError, match="gripper"):
                a.move_joints([0.0, 0.0, 0.0, 0.0, 0.0, 3.0])
            assert bus.goals() == []
            a.hold()
            assert all(bus.truth()["torque_enabled"])
            a.release()
            assert not any(bus.truth()["torque_enabled"])


def test_ctrl_c_in_a_script_stops_the_arm_smoothly_and_it_holds(tmp_path: Path) -> None:
    """A script ``with connect("so101", port=P) as a: a.move_to([0.2, 0.1, 0.2], speed=0.2)`` gets SIGINT
    mid-move: it ends with KeyboardInterrupt, the arm stopped short of the target and held there (torque on,
    still) -- not dropped, not run on to the target."""
    import os
    import signal
    import subprocess
    import sys

    config = tmp_path / "so101.toml"
    config.touch()
    script = ("from armctl.controller import connect\n"
              f"with connect('so101', port={{port!r}}, config={str(config)!r}) as a:\n"
              "    print('moving', flush=True)\n"
              "    a.move_to([0.2, 0.1, 0.2], speed=0.2)\n")
    fk = TipFK("so101")
    with start_bus("so101") as bus:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        proc = subprocess.Popen([sys.executable, "-c", script.format(port=bus.port)], cwd=str(tmp_path), env=env,
                                text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert proc.stdout is not None and proc.stdout.readline().strip() == "moving"
        bus.wait_until(lambda t: any(t["moving"]), timeout=20)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode != 0 and "KeyboardInterrupt" in err, err
        q = bus.q()
        time.sleep(0.5)
        assert all(bus.truth()["torque_enabled"])
        assert np.linalg.norm(fk(bus.q()) - fk(q)) < 0.001  # held where it stopped
        assert np.linalg.norm(fk(q) - [0.2, 0.1, 0.2]) > 0.01  # stopped, not run on to the target
