"""`hil loop --bus socketcan:vcan0`: the command starts its own plant process (UML guest).

Separate from test_can_vcan.py, whose module-wide plant process would otherwise answer
every SYNC a second time."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.vcan


def test_cli_loop_starts_its_own_plant_process(capsys):
    from harness.cli import main

    assert main(["loop", "--bus", "socketcan:vcan0", "--duration", "2.5"]) == 0
    out = capsys.readouterr().out
    assert "socketcan:vcan0, lockstep" in out and "settled to 0.02 rad at" in out


def test_cli_loop_realtime_with_a_separate_plant(capsys):
    from harness.cli import main

    rc = main(["loop", "--bus", "socketcan:vcan0", "--timing", "realtime", "--duration", "2.5"])
    out = capsys.readouterr().out
    print(out)
    assert "deadline misses" in out
    assert rc in (0, 1)     # a UML hiccup can fault a drive (RPDO timeout): reported, not hidden
