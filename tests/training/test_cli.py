"""`harvest train` as a command: outputs beside --out, and errors as one line with exit 2."""

import argparse
import dataclasses
import json

import pytest

from harvest_cli import train_command
from harvest_cli.errors import OneLineParser
from harvest_cli.train_command import main, register
from harvest_core.policies.bundle import load_bundle
from harvest_core.training import ppo
from harvest_core.training.config import DisruptionConfig, PenaltyConfig, PPOConfig, SmoothingConfig, field_docs


def _scenario_file(tmp_path, scenario):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(scenario.model_dump(mode="json")))
    return path


def _tiny_run(tmp_path, scenario, steps: int) -> list[str]:
    """`harvest train`'s arguments for a run of `steps` env steps on a tiny network, without --out."""
    return [
        "--scenario",
        str(_scenario_file(tmp_path, scenario)),
        "--steps",
        str(steps),
        "--num-envs",
        "16",
        "--train-max-steps",
        "8",
        "--config",
        '{"rollout_steps": 16, "hidden": [8, 8], "critic_hidden": [8, 8], "update_epochs": 1}',
    ]


def test_train_writes_bundle_curve_and_checkpoint(tmp_path, tiny_scenario, capsys):
    out = tmp_path / "p.safetensors"
    assert main([*_tiny_run(tmp_path, tiny_scenario, 512), "--out", str(out)]) == 0
    bundle = load_bundle(out)
    assert bundle.manifest.hidden == [8, 8]
    assert "harvest.training" in bundle.metadata
    header = (tmp_path / "p.curve.csv").read_text().splitlines()[0]
    assert header.startswith("update,env_steps")
    assert (tmp_path / "p.curve.png").stat().st_size > 0
    assert (tmp_path / "p.ckpt.pt").exists()
    assert "steps/s" in capsys.readouterr().err
    # Resuming a finished run trains nothing more and writes the same policy.
    first = out.read_bytes()
    checkpoint = str(tmp_path / "p.ckpt.pt")
    resume = [*_tiny_run(tmp_path, tiny_scenario, 512), "--out", str(out), "--quiet", "--resume", checkpoint]
    assert main(resume) == 0
    assert out.read_bytes() == first
    # Which parameters to write is not part of the training: a finished run writes its last ones.
    assert main([*resume, "--no-keep-best"]) == 0
    capsys.readouterr()
    assert main([*resume, "--lr", "0.5"]) == 2
    assert "these flags would change them: lr" in _one_error_line(capsys)


def _one_error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0], err
    assert "Traceback" not in err[0]
    return err[0]


def test_errors_are_one_line_exit_2(tmp_path, capsys):
    out = str(tmp_path / "p.safetensors")
    assert main(["--scenario", "preset:nope", "--out", out]) == 2
    assert "unknown preset" in _one_error_line(capsys)
    assert main(["--scenario", "preset:paper-4-targets", "--out", out, "--config", "{bad"]) == 2
    assert "--config" in _one_error_line(capsys)
    assert main(["--scenario", "preset:paper-4-targets", "--out", out, "--config", '{"warp": 9}']) == 2
    assert "warp" in _one_error_line(capsys)
    assert main(["--scenario", "preset:paper-4-targets", "--out", out, "--resume", str(tmp_path / "none.pt")]) == 2
    assert "checkpoint" in _one_error_line(capsys)
    assert main(["--scenario", "preset:paper-4-targets", "--out", str(tmp_path)]) == 2
    assert "is a folder" in _one_error_line(capsys)
    try:
        main(["--scenario", "preset:paper-4-targets", "--out", out, "--penalty", "huge"])
    except SystemExit as exc:
        assert exc.code == 2
    _one_error_line(capsys)


def test_register_adds_train_subcommand():
    parser = argparse.ArgumentParser(prog="harvest")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["train", "--scenario", "preset:paper-4-targets", "--out", "x.safetensors", "--smooth", "--steps", "3e6"]
    )
    assert args.smooth and args.total_steps == 3_000_000 and callable(args.func)


def _parser():
    parser = OneLineParser(prog="harvest train")
    train_command.add_arguments(parser)
    return parser


def test_every_config_field_is_documented_and_has_an_option():
    """One definition: each field's doc string is its --help text."""
    # argparse wraps lines at hyphens too ("action-\nuniform"): compare with those joined back.
    helptext = " ".join(_parser().format_help().split()).replace("- ", "-")
    for cls, prefix in (
        (PPOConfig, ""),
        (PenaltyConfig, ""),
        (SmoothingConfig, "smooth-"),
        (DisruptionConfig, "disrupt-"),
    ):
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            if f.name in train_command.NO_FLAG:
                continue
            assert len(docs.get(f.name, "")) > 10, f"{cls.__name__}.{f.name} has no doc"
            flag = train_command.FLAGS.get((cls.__name__, f.name), (f"--{prefix}{f.name.replace('_', '-')}",))[0]
            assert f"{flag} " in helptext and docs[f.name].replace("- ", "-") in helptext, (flag, docs[f.name])


def test_options_land_on_the_config():
    args = _parser().parse_args(
        [
            "--scenario",
            "s.json",
            "--out",
            "p",
            "--update-epochs",
            "3",
            "--no-anneal-lr",
            "--hidden",
            "8",
            "8",
            "--log-std-final",
            "none",
            "--activation",
            "relu",
            "--penalty",
            "large",
            "--smooth",
            "--smooth-hidden",
            "4",
            "--steps",
            "2e3",
            "--config",
            '{"gamma": 0.9, "num_minibatches": 4}',
        ]
    )
    cfg = train_command.build_config(args)
    assert (cfg.update_epochs, cfg.anneal_lr, cfg.hidden, cfg.log_std_final, cfg.activation) == (
        3,
        False,
        (8, 8),
        None,
        "relu",
    )
    assert (cfg.penalty.kind, cfg.smooth.hidden, cfg.total_steps, cfg.gamma, cfg.num_minibatches) == (
        "large",
        (4,),
        2000,
        0.9,
        4,
    )
    assert cfg.clip_coef == PPOConfig().clip_coef  # not given: the default


@pytest.mark.parametrize(
    "config, field",
    [
        ('{"update_epochs": "5"}', "update_epochs"),
        ('{"hidden": [8, 0]}', "hidden"),
        ('{"activation": "gelu"}', "activation"),
        ('{"anneal_lr": 1}', "anneal_lr"),
    ],
)
def test_config_values_of_the_wrong_kind_are_user_errors(tmp_path, capsys, config, field):
    assert (
        main(["--scenario", "preset:paper-4-targets", "--out", str(tmp_path / "p.safetensors"), "--config", config])
        == 2
    )
    line = _one_error_line(capsys)
    assert line.startswith("harvest: error: --config") and field in line


def _crash(*args, **kwargs):
    raise RuntimeError("a bug in the trainer")


def test_a_bug_is_an_internal_error_not_a_user_error(tmp_path, capsys, monkeypatch):
    """train used to print every exception as `harvest: error:`, and ignored HARVEST_DEBUG."""
    monkeypatch.delenv("HARVEST_DEBUG", raising=False)
    monkeypatch.setattr(ppo, "train", _crash)
    argv = ["--scenario", "preset:paper-4-targets", "--out", str(tmp_path / "p.safetensors"), "--quiet"]
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert line.startswith("harvest: internal error: RuntimeError: a bug in the trainer") and "HARVEST_DEBUG" in line
    monkeypatch.setenv("HARVEST_DEBUG", "1")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "_crash" in err and err.strip().endswith("a bug in the trainer")


def test_user_errors_stay_one_line_under_harvest_debug(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HARVEST_DEBUG", "1")
    assert main(["--scenario", "preset:nope", "--out", str(tmp_path / "p.safetensors")]) == 2
    line = _one_error_line(capsys)
    assert line.startswith("harvest: error:") and "unknown preset" in line


def test_disrupt_options_land_on_the_config():
    argv = ["--scenario", "s.json", "--out", "p", "--disrupt", "environment-uniform:0.15", "failure:0.3", "delay:1"]
    argv += ["action-uniform:0.05", "--disrupt-nominal-share", "0.4", "--disrupt-adversarial-every", "10"]
    argv += ["--init-from", "policies/paper-4-targets.safetensors", "--disrupt-privileged-critic"]
    argv += ["--disrupt-best-worst-max", "environment-uniform:0.15=1.5", "failure:0.3=2.5"]
    cfg = train_command.build_config(_parser().parse_args(argv))
    assert cfg.disrupt.privileged_critic
    assert cfg.disrupt.worst_bounds == {"environment-uniform:0.15": 1.5, "failure:0.3": 2.5}
    assert cfg.disrupt.components == ("environment-uniform:0.15", "failure:0.3", "delay:1", "action-uniform:0.05")
    assert cfg.disrupt.parsed[1] == ("failure", 0.3)
    assert (cfg.disrupt.nominal_share, cfg.disrupt.adversarial_every) == (0.4, 10)
    assert cfg.init_from == "policies/paper-4-targets.safetensors"
    assert PPOConfig.from_dict(cfg.to_dict()) == cfg  # what a checkpoint and the bundle's metadata keep
    plain = train_command.build_config(_parser().parse_args(["--scenario", "s.json", "--out", "p"]))
    assert plain.disrupt is None and plain.init_from is None


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--disrupt", "delay:1.5"], "whole number"),
        (["--disrupt", "failure:0"], "(0, 1]"),
        (["--disrupt", "environment-uniform:1"], "[0, 1)"),
        (["--disrupt", "dropout:1"], "[0, 1)"),
        (["--disrupt", "warp:1"], "cannot train under"),
        (["--disrupt-nominal-share", "0.5"], "needs --disrupt"),
        (["--disrupt-privileged-critic"], "needs --disrupt"),
        (
            ["--disrupt", "failure:0.5", "--disrupt-adversarial-every", "5", "--disrupt-best-worst-max", "failure:0.5"],
            "RATIO",
        ),
        (["--disrupt", "failure:0.5", "--disrupt-best-worst-max", "failure:0.5=2"], "adversarial search"),
        (["--disrupt", "delay:1", "--disrupt-nominal-share", "1.5"], "nominal_share"),
    ],
)
def test_bad_disruptions_are_one_line_exit_2(tmp_path, capsys, argv, words):
    out = str(tmp_path / "p.safetensors")
    try:
        rc = main(["--scenario", "preset:paper-4-targets", "--out", out, "--quiet", *argv])
    except SystemExit as exc:  # argparse's own usage errors
        rc = exc.code
    assert rc == 2
    assert words in _one_error_line(capsys)


def test_init_from_another_architecture_is_a_user_error(tmp_path, capsys):
    out = str(tmp_path / "p.safetensors")
    argv = ["--scenario", "preset:paper-4-targets", "--out", out, "--quiet", "--hidden", "8", "8"]
    assert main([*argv, "--init-from", "policies/paper-4-targets.safetensors"]) == 2
    assert "--init-from" in _one_error_line(capsys)
    assert main([*argv, "--init-from", str(tmp_path / "missing.safetensors")]) == 2
    _one_error_line(capsys)


def test_a_starting_file_moved_during_the_run_is_recorded_as_it_was(tmp_path, tiny_scenario, monkeypatch):
    """The digest of --init-from is the file the run started from, read before training, so a
    file renamed while a long run goes on neither fails the run at its end nor is misnamed."""
    args = [*_tiny_run(tmp_path, tiny_scenario, 256), "--quiet"]
    start = tmp_path / "start.safetensors"
    assert main([*args, "--out", str(start)]) == 0
    digest = load_bundle(start).sha256
    real_train = ppo.train

    def train_then_move(*a, **k):
        def log(line: str) -> None:  # the first progress line: the run has read its start
            if start.exists():
                start.rename(tmp_path / "moved.safetensors")

        return real_train(*a, **{**k, "log": log})

    monkeypatch.setattr(ppo, "train", train_then_move)
    out = tmp_path / "tuned.safetensors"
    assert main([*args, "--out", str(out), "--init-from", str(start)]) == 0
    training = json.loads(load_bundle(out).metadata["harvest.training"])
    assert training["init_from_sha256"] == digest
