"""rig.toml files in tests: a fast fake GRBL stage's settings, a writer, and the fixtures that
open them (a FakeGrbl on a pty; the simulated parts replaced by a FakeSimRig)."""

import pytest

from tactile_studio.rig import rig_build
from tests.fakes import FakeSimRig
from tests.fakes.grbl_device import FakeGrbl

FAST_STAGE = 'boot_wait_s = 0.0\npoll_interval_s = 0.02\nfeed_mm_min = 6000.0\nconnect_timeout_s = 2.0\n'


def write(tmp_path, text, name="rig.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.fixture
def device(tmp_path):
    """A fake GRBL board at ``tmp_path / "ttyGRBL"``."""
    with FakeGrbl(tmp_path / "ttyGRBL") as dev:
        yield dev


@pytest.fixture
def fake_sim(monkeypatch):
    """The simulated rigs a rig.toml opens, as FakeSimRigs (the list of those opened)."""
    opened = []

    def open_sim(task, level, seed):
        opened.append(FakeSimRig(task))
        return opened[-1]

    monkeypatch.setattr(rig_build, "_open_sim_rig", open_sim)
    return opened
