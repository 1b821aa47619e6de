"""The `main-env` command: demo, dataset subcommands, help and one-line errors."""

from __future__ import annotations

import subprocess
import sys

import cv2
import pytest

from main_env.cli import build_parser, main


def test_demo_runs_the_policies_and_writes_its_pictures(tiny_root, tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--data", str(tiny_root), "--episodes", "1",
            "--max-cycles", "2", "--quiet"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    for name in ("nocomm", "allcomm", "oracle", "handshake", "ppo"):  # the shipped two
        assert f"| {name} |" in text
    for png in ("mosaic.png", "pareto.png", "dataset.png"):
        pic = cv2.imread(str(out / png))
        assert pic is not None and pic.std() > 10
    last = text.strip().splitlines()[-1]
    assert str(out / "mosaic.png") in last and "demo finished" in last


def test_dataset_subcommands(tiny_root, tmp_path, capsys):
    assert main(["dataset", "info", str(tiny_root), "--samples", "2"]) == 0
    text = capsys.readouterr().out
    assert "episodes  4" in text and "building" in text and "overlap" in text
    png = tmp_path / "view.png"
    assert main(["dataset", "view", str(tiny_root), "--out", str(png), "--episode", "1"]) == 0
    assert cv2.imread(str(png)) is not None
    assert main(["dataset", "view", str(tiny_root), "--out", str(png), "--t", "50"]) == 2
    assert "--t 50 is outside" in capsys.readouterr().err
    data = tmp_path / "gen"
    assert main(["dataset", "generate", "--out", str(data), "--preset", "tiny",
                 "--episodes", "1", "--quiet"]) == 0
    assert main(["dataset", "verify", str(data)]) == 0


def test_errors_are_one_line(tmp_path, capsys):
    assert main(["dataset", "info", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]


@pytest.mark.parametrize("argv", [[], ["demo"], ["dataset"], ["dataset", "generate"],
                                  ["dataset", "verify"], ["dataset", "info"],
                                  ["dataset", "view"], ["model", "train"], ["model", "eval"],
                                  ["model", "table"], ["env", "render"],
                                  ["env", "precompute"], ["policy", "plot"]])
def test_help_of_every_command(argv):
    text = subprocess.run([sys.executable, "-m", "main_env.cli", *argv, "--help"],
                          capture_output=True, text=True, check=True).stdout
    assert "usage: main-env" in text
    if argv and argv[-1] in ("generate", "view", "render", "precompute"):
        assert "--out" in text


def test_building_the_parser_imports_neither_torch_nor_trimesh():
    # `main-env --help` and every argument error are fast because the registries' names
    # (presets, variants, codecs) load only when a value is checked.
    code = ("import sys; from main_env.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'trimesh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_unknown_policy_is_named_first(capsys):
    assert main(["policy", "eval", "--policies", "nocomm,nosuchpolicy"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown policy 'nosuchpolicy'" in err[0], err


def test_an_error_starts_its_own_line_after_a_progress_bar(capsys):
    from tqdm import tqdm

    from main_env.cli import _close_progress_bars

    bar = tqdm(total=3, desc="work")
    bar.update(1)
    _close_progress_bars()  # what main() does before printing an error
    assert bar not in getattr(tqdm, "_instances", set())
    assert capsys.readouterr().err.endswith("\n")


def test_env_render_takes_any_registered_policy_and_writes_a_shareable_file(
        tiny_root, tmp_path, capsys):
    out = tmp_path / "ep.gif"
    argv = ["env", "render", "--data", str(tiny_root), "--out", str(out), "--max-cycles",
            "2", "--policy", "random1", "--quiet"]
    assert main(argv) == 0
    assert "(2 frames)" in capsys.readouterr().out
    assert out.stat().st_mode & 0o044 == 0o044  # readable by others, as the PNGs are


def test_parser_rejects_unknown_preset():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["dataset", "generate", "--out", "x", "--preset", "nope"])


@pytest.mark.parametrize("old, new", [("--pool", "--degradation-pool"),
                                      ("--pose-pool=2", "--pose-noise-pool"),
                                      ("--image-pool", "--image-downsample")])
def test_a_renamed_flag_names_its_new_name(old, new, capsys):
    with pytest.raises(SystemExit):
        main(["policy", "eval", "--policies", "nocomm", "--out", "x", old, "2"])
    assert f"is now {new}" in capsys.readouterr().err


def test_env_precompute(tiny_root, tmp_path, capsys):
    out = tmp_path / "store"
    argv = ["env", "precompute", "--data", str(tiny_root), "--out", str(out), "--split",
            "test", "--degradation-pool", "1", "--num-drones", "2", "--quiet"]
    assert main(argv) == 0
    # 6 steps x 2 ordered pairs x (2 x 2 frame pairs - 1 with both degraded)
    assert "1 episodes written, 0 already there, 36 alignments" in capsys.readouterr().out
    assert main(argv) == 0
    assert "0 episodes written, 1 already there" in capsys.readouterr().out


def test_policy_commands_pass_environment_options_through():
    from main_env.cli import _env_config, build_parser

    args = build_parser().parse_args(["policy", "train", "--out", "x", "--key-grid", "2",
                                      "--degradation-pool", "4", "--lambda-bytes", "0.01"])
    cfg = _env_config(args)
    assert cfg["key_grid"] == 2 and cfg["degradation_pool"] == 4
    assert cfg["lambda_bytes"] == 0.01
    assert "key_grid" not in _env_config(build_parser().parse_args(
        ["policy", "eval", "--policies", "nocomm", "--out", "x"]))


def test_policy_eval_takes_the_split(tiny, tiny_root, tmp_path, capsys):
    import json

    argv = ["policy", "eval", "--policies", "nocomm", "--data", str(tiny_root), "--seeds", "1",
            "--episodes", "1", "--max-cycles", "1", "--quiet"]
    for split in ("val", "test"):
        assert main([*argv, "--split", split, "--out", str(tmp_path / split)]) == 0
        doc = json.loads((tmp_path / split / "results.json").read_text())
        assert doc["env_config"]["split"] == split
    assert {id(e) for e in tiny.split("val")}.isdisjoint(id(e) for e in tiny.split("test"))
    with pytest.raises(SystemExit):
        main([*argv, "--split", "dev", "--out", str(tmp_path / "dev")])
    assert "invalid choice: 'dev'" in capsys.readouterr().err


def test_policy_train_refuses_ppo_options_for_handshake(tmp_path, capsys):
    argv = ["policy", "train", "--algo", "handshake", "--out", str(tmp_path / "hs"),
            "--gamma", "0", "--prior", "handshake"]
    assert main(argv) != 0
    err = capsys.readouterr().err
    assert "--gamma, --prior: PPO options" in err
    assert not (tmp_path / "hs").exists()
