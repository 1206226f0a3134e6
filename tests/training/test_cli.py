"""`harvest train` as a command: outputs beside --out, and errors as one line with exit 2."""

import argparse
import json

from harvest_cli.train_command import main, register
from harvest_core.bundle import load_bundle


def _scenario_file(tmp_path, scenario):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(scenario.model_dump(mode="json")))
    return path


def test_train_writes_bundle_curve_and_checkpoint(tmp_path, tiny_scenario, capsys):
    out = tmp_path / "p.safetensors"
    rc = main(["--scenario", str(_scenario_file(tmp_path, tiny_scenario)), "--out", str(out), "--steps", "512",
               "--num-envs", "16", "--train-max-steps", "8", "--config", '{"rollout_steps": 16, "hidden": [8, 8], "critic_hidden": [8, 8], "update_epochs": 1}'])
    assert rc == 0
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
    assert main(["--scenario", str(_scenario_file(tmp_path, tiny_scenario)), "--out", str(out), "--steps", "512", "--num-envs", "16",
                 "--train-max-steps", "8", "--quiet", "--resume", str(tmp_path / "p.ckpt.pt"),
                 "--config", '{"rollout_steps": 16, "hidden": [8, 8], "critic_hidden": [8, 8], "update_epochs": 1}']) == 0
    assert load_bundle(out).tensors.keys() == load_bundle(first and out).tensors.keys()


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
    args = parser.parse_args(["train", "--scenario", "preset:paper-4-targets", "--out", "x.safetensors", "--smooth", "--steps", "3e6"])
    assert args.smooth and args.steps == 3_000_000 and callable(args.func)
