"""The driver's remedies, shown to a person in the words of the interface they use."""

import ast
from pathlib import Path

import pytest

from tactile_studio.wording import STAGE_CALL, for_cli, for_studio

RIG = Path(__file__).resolve().parents[1] / "tactile_studio" / "rig"


def driver_texts() -> list[str]:
    """Every string the rig's code holds that names a stage method (messages, reasons, notes)."""
    found = []
    for path in sorted(RIG.rglob("*.py")):
        tree = ast.parse(path.read_text())
        docstrings = {id(n.body[0].value) for n in ast.walk(tree)
                      if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
                      and n.body and isinstance(n.body[0], ast.Expr)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
                if STAGE_CALL.search(node.value):
                    found.append(node.value)
    return found


def test_the_driver_has_such_texts():
    texts = driver_texts()
    assert any("call unlock() before moving it again" in t for t in texts)  # the simulated stage's
    assert len(texts) > 10


@pytest.mark.parametrize("face", [for_studio, lambda t: for_cli(t, "rig.toml")], ids=["studio", "cli"])
def test_no_method_call_reaches_a_person(face):
    left = [(t, face(t)) for t in driver_texts() if STAGE_CALL.search(face(t))]
    assert not left, left


def test_the_studio_says_press_unlock_and_the_cli_names_the_command():
    text = "the stage is stopped; call unlock() before moving it again"
    assert for_studio(text) == "the stage is stopped; press Unlock before moving it again"
    assert for_cli(text, "rig.toml") == ("the stage is stopped; run `tactile-studio stage --rig rig.toml unlock` "
                                         "before moving it again")
    assert for_studio("homing lock: home(), or unlock() to move") == "homing lock: press Home, or press Unlock to move"
    assert for_studio("the stage is locked until unlock()") == "the stage is locked until you press Unlock"
    assert for_cli("lost; reconnect with unlock()") == "lost; run `tactile-studio stage unlock`"
    assert for_studio("stopped by stop() at (1, 2, 3) mm") == "stopped by STOP at (1, 2, 3) mm"
