"""The command line: ``mimo-cmp list``, ``mimo-cmp run NAME`` and the study scripts."""

import json
import math
import subprocess
import sys
import types
from pathlib import Path

import pandas as pd
import pytest

from mimo_cmp import __version__
from mimo_cmp.cli import main
from mimo_cmp.studies import STUDIES

REPO = Path(__file__).resolve().parents[1]
FAKE_MODULE = "mimo_cmp_test_fake_study"


def _exit_code(argv):
    """``main(argv)`` as an exit code, whether it returns it or argparse raises it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return 0 if exc.code is None else exc.code


@pytest.fixture
def fake_study(monkeypatch):
    """A tiny study registered as ``fake``: option ``--alpha``, writes one table, records alpha."""
    mod = types.ModuleType(FAKE_MODULE)
    mod.DESCRIPTION = "A fake study for the CLI tests"
    mod.calls = []

    def add_arguments(parser):
        parser.add_argument("--alpha", type=float, default=1.0)

    def run(ctx, args):
        mod.calls.append(args)
        ctx.record(alpha=args.alpha, quick=ctx.quick)
        ctx.write_table("fake_table", pd.DataFrame({"alpha": [args.alpha], "twice": [2 * args.alpha]}))

    mod.add_arguments = add_arguments
    mod.run = run
    monkeypatch.setitem(sys.modules, FAKE_MODULE, mod)
    monkeypatch.setitem(STUDIES, "fake", FAKE_MODULE)
    return mod


def test_list_names_every_study(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in STUDIES:
        assert name in out


def test_list_reports_a_study_that_does_not_import(monkeypatch, capsys):
    monkeypatch.setitem(STUDIES, "broken", "mimo_cmp_no_such_module_for_tests")
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("broken"))
    assert "cannot import" in line and "ModuleNotFoundError" in line
    assert "Traceback" not in out
    # the other studies are still listed
    assert "benchmark" in out


def test_run_a_study_that_does_not_import(monkeypatch, capsys):
    monkeypatch.setitem(STUDIES, "broken", "mimo_cmp_no_such_module_for_tests")
    assert _exit_code(["run", "broken"]) == 1
    err = capsys.readouterr().err
    assert "cannot import study 'broken'" in err and "Traceback" not in err


def test_unknown_study_exits_2_and_names_the_known_ones(capsys):
    assert _exit_code(["run", "nonexistent"]) == 2
    err = capsys.readouterr().err
    assert "nonexistent" in err
    for name in STUDIES:
        assert name in err


def test_run_without_name_exits_2(capsys):
    assert _exit_code(["run"]) == 2
    assert "benchmark" in capsys.readouterr().err


def test_no_command_exits_2(capsys):
    assert _exit_code([]) == 2


def test_version(capsys):
    assert _exit_code(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_fake_study_end_to_end(fake_study, tmp_path, capsys):
    assert main(["run", "fake", "--out", str(tmp_path), "--seed", "7", "--quick", "--alpha", "3"]) == 0
    out_dir = tmp_path / "fake"
    assert (out_dir / "fake_table.csv").is_file()
    assert (out_dir / "fake_table.md").is_file()
    assert pd.read_csv(out_dir / "fake_table.csv")["twice"].tolist() == [6.0]
    manifest = json.loads((out_dir / "manifest.json").read_text())
    for key in ("version", "git_commit", "libraries", "parameters", "seed"):
        assert key in manifest
    assert manifest["version"] == __version__
    assert manifest["seed"] == 7
    assert manifest["quick"] is True
    assert "numpy" in manifest["libraries"] and "pandas" in manifest["libraries"]
    assert manifest["parameters"]["alpha"] == 3.0
    assert manifest["command"][:3] == ["mimo-cmp", "run", "fake"]
    assert {"fake_table.csv", "fake_table.md"} <= set(manifest["files"])
    # the option reached the study
    (args,) = fake_study.calls
    assert args.alpha == 3.0 and args.seed == 7 and args.quick
    out = capsys.readouterr().out
    assert "| alpha | twice |" in out  # verbose: the table is printed
    assert str(out_dir) in out  # and where the files went


def test_quiet_prints_only_where_the_files_went(fake_study, tmp_path, capsys):
    assert main(["run", "fake", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "| alpha |" not in out
    assert out.count("\n") == 1 and str(tmp_path / "fake") in out


def test_default_options(fake_study, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "fake", "--quiet"]) == 0
    (args,) = fake_study.calls
    assert (args.out, args.seed, args.quick, args.alpha) == ("results", 0, False, 1.0)
    assert (tmp_path / "results" / "fake" / "manifest.json").is_file()


def test_options_before_the_name(fake_study, tmp_path):
    assert main(["run", "--alpha", "2", "--out", str(tmp_path), "fake", "--quiet"]) == 0
    assert fake_study.calls[0].alpha == 2.0


@pytest.mark.parametrize("argv", [["--beta", "1"], ["--seed", "-1"], ["--seed", "x"], ["--alpha", "abc"]],
                         ids=["unknown-option", "negative-seed", "bad-seed", "bad-study-option"])
def test_bad_options_exit_nonzero(fake_study, tmp_path, argv, capsys):
    assert _exit_code(["run", "fake", "--out", str(tmp_path), *argv]) != 0
    assert "error" in capsys.readouterr().err
    assert not fake_study.calls
    assert not (tmp_path / "fake" / "manifest.json").exists()


def test_study_help_lists_its_options(fake_study, capsys):
    assert _exit_code(["run", "fake", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--alpha" in out and "--quick" in out and "A fake study" in out
    assert not fake_study.calls


def test_python_dash_m(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mimo_cmp", "list"], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "benchmark" in proc.stdout


@pytest.mark.skipif(not (REPO / "studies").is_dir(), reason="not run from a checkout")
@pytest.mark.parametrize("name", sorted(STUDIES))
def test_every_study_has_a_script(name):
    script = REPO / "studies" / f"{name}.py"
    assert script.is_file(), f"studies/{name}.py is missing (every registered study has one)"
    text = script.read_text()
    assert f"mimo_cmp.studies.{name}" in text
    assert f'main(["run", "{name}", *sys.argv[1:]])' in text


@pytest.mark.skipif(not (REPO / "studies").is_dir(), reason="not run from a checkout")
def test_study_script_runs(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "studies" / "benchmark.py"), "--help"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "--batch" in proc.stdout
    proc = subprocess.run([sys.executable, str(REPO / "studies" / "table1.py"), "--no-such-option"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 2 and "unrecognized arguments" in proc.stderr


@pytest.mark.slow
def test_benchmark_quick(tmp_path):
    # about 10 s: it is run, but its timings are never asserted (machine dependent)
    assert main(["run", "benchmark", "--quick", "--quiet", "--out", str(tmp_path)]) == 0
    out_dir = tmp_path / "benchmark"
    table = pd.read_csv(out_dir / "benchmark.csv")
    assert list(table.columns) == ["case", "wall_time_s", "ratio_to_simulate", "runs", "cpu_time_s", "notes"]
    # one run compiled, with the PI inside the engine and on NumPy, the batch (50 runs: the PI called from
    # Python), two baselines, their extrapolations
    from mimo_cmp.sim.engine import engine_mode

    compiled = engine_mode() == "compiled"  # without a compiler: no row of the PI inside the engine
    assert len(table) == 7 + compiled
    assert table["case"].str.contains("the PI inside the engine").sum() == compiled
    for col in ("wall_time_s", "ratio_to_simulate"):
        assert all(math.isfinite(v) and v > 0 for v in table[col])
    assert set(table["runs"]) == {1, 50}
    acc = pd.read_csv(out_dir / "benchmark_accuracy.csv")
    assert all(math.isfinite(v) and v >= 0 for v in acc["max_abs_dp_kpa"])
    params = json.loads((out_dir / "manifest.json").read_text())["parameters"]
    import inspect

    from mimo_cmp.sim.simulator import simulate

    default_sub = inspect.signature(simulate).parameters["n_substeps"].default
    assert params["batch_runs"] == 50 and params["n_substeps"] == default_sub
    assert params["baseline_horizon_s"] == {"solve_ivp": 1.0, "python_control": 1.0}
    # the engine that ran is recorded, and the acceptance figures are tabulated
    assert params["engine"]["mode"] in ("compiled", "numpy")
    accept = pd.read_csv(out_dir / "benchmark_acceptance.csv")
    assert accept["figure"].str.contains("python-control").any()


# --------------------------------------------------------------------------- a user's mistake: one line, exit 2
def _one_error_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def checked_study(fake_study):
    """The fake study with a ``check_arguments`` that refuses ``--alpha`` below 0."""

    def check_arguments(args):
        if args.alpha < 0:
            raise ValueError(f"--alpha must be >= 0, got {args.alpha}")

    fake_study.check_arguments = check_arguments
    return fake_study


def test_check_arguments_refuses_before_the_study_runs(checked_study, tmp_path, capsys):
    assert main(["run", "fake", "--out", str(tmp_path), "--alpha", "-1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line == "mimo-cmp: error: --alpha must be >= 0, got -1.0"
    assert not checked_study.calls
    assert not (tmp_path / "fake").exists()  # nothing was created either


def test_argparse_error_is_one_line_naming_the_option(fake_study, tmp_path, capsys):
    assert _exit_code(["run", "fake", "--out", str(tmp_path), "--alpha", "abc"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith("mimo-cmp run fake: error: argument --alpha: invalid float value: 'abc'")
    assert "--help" in line  # where the usage is


def test_unwritable_out_is_found_before_the_study_runs(fake_study, tmp_path, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("a file where the results folder should be")
    assert main(["run", "fake", "--out", str(blocker)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith("mimo-cmp: error: --out ") and str(blocker) in line
    assert not fake_study.calls


def test_input_error_while_running_is_one_line(fake_study, tmp_path, capsys):
    from mimo_cmp import validation

    def run(ctx, args):
        fake_study.calls.append(args)
        validation.positive("duration", -1.0, unit="s")

    fake_study.run = run
    assert main(["run", "fake", "--out", str(tmp_path)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line == "mimo-cmp: error: duration must be > 0 s, got -1"
    assert not (tmp_path / "fake" / "manifest.json").exists()
    # --traceback shows where it came from
    with pytest.raises(validation.InputValueError, match="duration"):
        main(["run", "fake", "--out", str(tmp_path), "--traceback"])


@pytest.mark.parametrize("error", [ValueError("a bug deep inside"), RuntimeError("a bug"), IndexError("a bug")],
                         ids=["ValueError", "RuntimeError", "IndexError"])
def test_a_bug_while_running_keeps_its_traceback(fake_study, tmp_path, error):
    # only errors of the input checks (mimo_cmp.validation.InputError) are a user's mistake while running
    def run(ctx, args):
        raise error

    fake_study.run = run
    with pytest.raises(type(error), match="bug"):
        main(["run", "fake", "--out", str(tmp_path)])


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--robust-controllers", "lqii"], ["--robust-controllers", "'lqii'", "did you mean 'lqi'"]),
        (["--controllers", "pi_paper_t2", "nope"], ["--controllers", "'nope'"]),
        (["--params", "no_such_head.toml"], ["--params", "no_such_head.toml"]),
        (["--n-jobs", "0"], ["--n-jobs", "0"]),
        (["--no-robustness", "--robust-controllers", "lqi"], ["--robust-controllers", "--no-robustness"]),
    ],
    ids=["misspelled-robust-controller", "unknown-controller", "missing-params", "zero-jobs", "contradiction"],
)
def test_comparison_checks_its_arguments_before_it_starts(argv, named, tmp_path, capsys):
    assert _exit_code(["run", "comparison", "--out", str(tmp_path), *argv]) == 2
    line = _one_error_line(capsys.readouterr().err)
    for text in named:
        assert text in line, line
    assert not (tmp_path / "comparison").exists()  # refused before anything ran or was written


def test_console_error_is_one_line_in_a_subprocess(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mimo_cmp", "run", "comparison", "--robust-controllers", "lqii",
                           "--out", str(tmp_path)], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 2
    line = _one_error_line(proc.stderr)
    assert line.startswith("mimo-cmp: error: --robust-controllers: unknown controller 'lqii'")
