"""CLI defaults are the config dataclasses' own: every command builds, from its required
options alone, exactly the config the library builds from the same arguments."""

from __future__ import annotations

import dataclasses
import importlib

import pytest

from wmgen import cli

# command: (required argv, module and function that receive the config, its class, the required fields)
COMMANDS = {
    "collect": (["--out", "x"], "wmgen.data.collect", "collect", "CollectConfig", {"out": "x"}),
    "train": (["--data", "d", "--out", "o"], "wmgen.training.loop", "train", "TrainConfig",
              {"data": "d", "out": "o"}),
    "eval": (["--checkpoint", "c", "--out", "r.json"], "wmgen.eval.runner", "check_outputs", "EvalConfig",
             {"checkpoint": "c", "out": "r.json"}),
    "view": ([], "wmgen.viewer.server", "ViewerServer", "ViewConfig", {}),
    "decode": (["--out", "o", "--scenario", "highway"], "wmgen.studio.decode", "run_decode", "DecodeConfig",
               {"out": "o", "scenario": "highway"}),
    "train-vae": (["--data", "d", "--out", "o"], "wmgen.training.vae", "train_vae", "TrainVAEConfig",
                  {"data": "d", "out": "o"}),
    "train-decoder": (["--checkpoint", "c", "--data", "d", "--out", "o"], "wmgen.training.decoder_train",
                      "train_decoder", "TrainDecoderConfig", {"checkpoint": "c", "data": "d", "out": "o"}),
    "report": (["--checkpoint", "c", "--out", "r.html"], "wmgen.report", "build_report", "ReportConfig",
               {"checkpoint": "c", "out": "r.html"}),
    "demo": ([], "wmgen.demo", "run_demo", "DemoConfig", {}),
    "fidelity": (["--checkpoint", "c", "--out", "f.json"], "wmgen.fidelity.run", "run_fidelity", "FidelityConfig",
                 {"checkpoint": "c", "out": "f.json"}),
}
# where the command line deliberately differs from the library, explained at the field
CLI_ONLY = {"collect": {"preset": "small"}}  # CollectConfig.preset: the tests' datasets stay tiny
NO_CONFIG = ["info", "compare", "decoders", "scenarios"]


class _Built(Exception):
    """Carries the config a command handed to the library, so that nothing runs."""


def _subparsers() -> dict:
    return cli.build_parser()._subparsers._group_actions[0].choices


def test_every_command_is_checked():
    assert sorted(_subparsers()) == sorted([*COMMANDS, *NO_CONFIG])


@pytest.mark.parametrize("cmd", COMMANDS)
def test_command_builds_the_dataclass_defaults(cmd, monkeypatch):
    argv, module, fn, cls_name, required = COMMANDS[cmd]
    mod = importlib.import_module(module)

    def receive(cfg, *args, **kwargs):
        raise _Built(cfg)

    monkeypatch.setattr(mod, fn, receive)
    with pytest.raises(_Built) as built:
        cli.main([cmd, *argv])
    cfg = built.value.args[0]
    cls = type(cfg)
    assert cls.__name__ == cls_name
    assert cfg == cls(**required, **CLI_ONLY.get(cmd, {}))


@pytest.mark.parametrize("cmd", COMMANDS)
def test_help_shows_the_dataclass_default(cmd):
    """An option named like a config field has that field's default, and its help shows it."""
    _, module, _, cls_name, required = COMMANDS[cmd]
    cls = getattr(importlib.import_module(module), cls_name)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    checked = 0
    for action in _subparsers()[cmd]._actions:
        if action.dest not in fields or action.dest in required:
            continue
        want = CLI_ONLY.get(cmd, {}).get(action.dest, fields[action.dest].default)
        got = tuple(action.default) if isinstance(action.default, list) else action.default
        if want == () and got is None:  # a repeatable or list option not given builds the empty tuple
            got = ()
        assert got == want, f"{cmd} --{action.dest}: CLI default {got!r}, {cls_name} default {want!r}"
        if want not in (None, False, "", ()) and "(default" in (action.help or ""):
            assert f"default {cli._show(want)}" in action.help, action.help
        checked += 1
    assert checked >= 3


@pytest.mark.parametrize("cmd", [*COMMANDS, *NO_CONFIG])
def test_every_command_help_exits_0(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([cmd, "--help"])
    assert e.value.code == 0
    assert "usage: wmgen " + cmd in capsys.readouterr().out


def test_defaults_helper():
    @dataclasses.dataclass
    class Cfg:
        need: str
        n: int = 3
        names: tuple[str, ...] = ("a", "b")
        extra: dict = dataclasses.field(default_factory=dict)

    assert cli._defaults(Cfg) == {"n": 3, "names": ("a", "b"), "extra": {}}
    assert cli._defaults(Cfg, n=4)["n"] == 4
    with pytest.raises(TypeError, match="no defaulted field.*nope"):
        cli._defaults(Cfg, nope=1)
    assert cli._show(("a", "b")) == "a,b" and cli._show([0.5, 1.0]) == "0.5,1" and cli._show(1e-3) == "0.001"
