"""Study outputs: Markdown tables, the manifest, the git commit."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mimo_cmp import __version__
from mimo_cmp.reporting import (
    StudyContext,
    git_commit,
    library_versions,
    markdown_table,
)


def _strict_json(text):
    """Parse JSON, refusing the non-standard NaN / Infinity literals."""

    def refuse(name):
        raise ValueError(f"invalid JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_markdown_table_exact():
    df = pd.DataFrame({
        "name": ["x", "y", "z"],
        "value": [1.23456, np.inf, np.nan],
        "ok": [True, False, True],
        "n": [3, 40, 500],
    })
    assert markdown_table(df) == (
        "| name | value | ok | n |\n"
        "|---|---|---|---|\n"
        "| x | 1.235 | yes | 3 |\n"
        "| y | inf | no | 40 |\n"
        "| z | nan | yes | 500 |\n"
    )


def test_markdown_table_floatfmt_and_empty():
    df = pd.DataFrame({"a": [0.5, 2.0]})
    assert markdown_table(df, floatfmt="{:.2f}") == "| a |\n|---|\n| 0.50 |\n| 2.00 |\n"
    assert markdown_table(pd.DataFrame({"a": [], "b": []})) == "| a | b |\n|---|---|\n"


def test_write_table_csv_md_and_title(tmp_path, capsys):
    ctx = StudyContext("t", out_root=tmp_path, verbose=False)
    df = pd.DataFrame({"a": [1.0 / 3.0], "b": ["s"]})
    ctx.write_table("tab", df, title="Title")
    assert (tmp_path / "t" / "tab.md").read_text() == "### Title\n\n| a | b |\n|---|---|\n| 0.3333 | s |\n"
    back = pd.read_csv(tmp_path / "t" / "tab.csv")
    assert back["a"][0] == pytest.approx(1.0 / 3.0, rel=1e-9)  # CSV keeps full precision
    assert capsys.readouterr().out == ""  # not verbose: nothing printed
    assert ctx.files == ["tab.csv", "tab.md"]


def test_manifest_round_trip_with_numpy_and_inf(tmp_path):
    ctx = StudyContext("m", out_root=tmp_path, seed=np.int64(5), quick=True, verbose=False, argv=["prog", "x"])
    ctx.record(
        f64=np.float64(1.5),
        f32=np.float32(0.25),
        i64=np.int64(7),
        flag=np.bool_(True),
        arr=np.arange(3),
        mat=np.eye(2),
        inf=np.inf,
        ninf=-np.inf,
        nan=float("nan"),
        nested={"a": (np.float64(2.0), [np.inf]), 3: np.int32(4)},
        path=Path("/some/where"),
        none=None,
    )
    text = ctx.write_manifest().read_text()
    m = _strict_json(text)  # valid, standard JSON
    p = m["parameters"]
    assert p["f64"] == 1.5 and p["f32"] == 0.25 and p["i64"] == 7 and p["flag"] is True
    assert p["arr"] == [0, 1, 2] and p["mat"] == [[1.0, 0.0], [0.0, 1.0]]
    assert p["inf"] == "inf" and p["ninf"] == "-inf" and p["nan"] == "nan"
    assert p["nested"] == {"a": [2.0, ["inf"]], "3": 4}
    assert p["path"] == "/some/where" and p["none"] is None
    assert m["seed"] == 5 and m["quick"] is True and m["study"] == "m"
    assert m["version"] == __version__
    assert m["command"] == ["prog", "x"]
    assert "numpy" in m["libraries"]
    assert m["wall_time_s"] >= 0
    # writing again gives the same parameters (round trip is stable)
    assert _strict_json(ctx.write_manifest().read_text())["parameters"] == p


def test_library_versions_only_installed():
    v = library_versions()
    assert v["numpy"] == np.__version__
    assert "not_a_real_library" not in v


def test_git_commit_none_outside_a_repository(tmp_path, monkeypatch):
    # make sure git does not find a repository above tmp_path either
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path.parent))
    (tmp_path / "module.py").write_text("")
    assert git_commit(tmp_path / "module.py") is None


def test_git_commit_none_without_git(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no git executable on the PATH
    assert git_commit(tmp_path / "module.py") is None


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_git_commit_inside_this_checkout():
    here = Path(__file__)
    proc = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here.parent, capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip("the tests are not in a git checkout")
    commit = git_commit(here)
    assert commit is not None
    assert commit.removesuffix("+dirty") == proc.stdout.strip()


# --------------------------------------------------------------------------- a rerun into the same folder
def _run(root, tables, *, argv, extra_files=(), start=True):
    """One study run writing ``tables`` (stems) into ``root/s``; returns its manifest."""
    ctx = StudyContext("s", out_root=root, verbose=False, argv=argv)
    if start:
        ctx.start()
    for stem in tables:
        ctx.write_table(stem, pd.DataFrame({"a": [1.0]}))
    for name in extra_files:
        ctx.write_text(name, "{}")
    return _strict_json(ctx.write_manifest().read_text())


def test_rerun_with_fewer_outputs_removes_the_previous_runs_files(tmp_path):
    _run(tmp_path, ["main", "robustness_summary"], argv=["mimo-cmp", "run", "s"])
    m = _run(tmp_path, ["main"], argv=["mimo-cmp", "run", "s", "--no-robustness"])
    folder = tmp_path / "s"
    assert sorted(p.name for p in folder.iterdir()) == ["main.csv", "main.md", "manifest.json"]
    assert m["files"] == ["main.csv", "main.md"]
    assert m["removed_stale_files"] == ["robustness_summary.csv", "robustness_summary.md"]
    assert m["previous_run"]["command"] == ["mimo-cmp", "run", "s"]
    assert m["unlisted_files"] == [] and m["kept_caches"] == []


def test_rerun_leaves_files_no_manifest_listed_and_caches(tmp_path):
    _run(tmp_path, ["main", "extra"], argv=["first"], extra_files=["bound_cache.json"])
    (tmp_path / "s" / "my_notes.txt").write_text("mine")
    m = _run(tmp_path, ["main"], argv=["second"])
    folder = tmp_path / "s"
    assert (folder / "my_notes.txt").read_text() == "mine"  # never listed by a manifest: not ours
    assert (folder / "bound_cache.json").is_file()  # a cache keyed by its inputs is kept
    assert not (folder / "extra.csv").exists()
    assert m["unlisted_files"] == ["my_notes.txt"]
    assert m["kept_caches"] == ["bound_cache.json"]
    assert m["removed_stale_files"] == ["extra.csv", "extra.md"]


def test_a_failed_run_leaves_no_manifest_and_the_next_run_still_tidies(tmp_path):
    _run(tmp_path, ["main", "old"], argv=["first"])
    folder = tmp_path / "s"
    failed = StudyContext("s", out_root=tmp_path, verbose=False, argv=["failed"])
    failed.start()
    failed.write_table("main", pd.DataFrame({"a": [2.0]}))  # ... and then the run stops with an error
    assert not (folder / "manifest.json").exists()  # no manifest describes files it did not write
    m = _run(tmp_path, ["main"], argv=["third"])
    assert m["removed_stale_files"] == ["old.csv", "old.md"]
    assert not (folder / ".previous_manifest.json").exists()


def test_without_start_the_manifest_still_tidies(tmp_path):
    _run(tmp_path, ["main", "old"], argv=["first"], start=False)
    m = _run(tmp_path, ["main"], argv=["second"], start=False)
    assert m["removed_stale_files"] == ["old.csv", "old.md"]


def test_a_manifest_of_another_study_or_a_path_is_not_trusted(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "keep.csv").write_text("x")
    (tmp_path / "outside.csv").write_text("x")
    (folder / "manifest.json").write_text(json.dumps({"study": "other", "files": ["keep.csv"]}))
    m = _run(tmp_path, ["main"], argv=["x"])
    assert (folder / "keep.csv").is_file() and m["removed_stale_files"] == []
    (folder / "manifest.json").write_text(json.dumps({"study": "s", "files": ["../outside.csv", "keep.csv"]}))
    m = _run(tmp_path, ["main"], argv=["y"])
    assert (tmp_path / "outside.csv").is_file()  # only plain names inside the study folder are removed
    assert m["removed_stale_files"] == ["keep.csv"]


def test_check_writable(tmp_path):
    from mimo_cmp.validation import InputValueError

    ctx = StudyContext("s", out_root=tmp_path / "new" / "results", verbose=False)
    assert ctx.check_writable() == tmp_path / "new" / "results" / "s"
    assert list((tmp_path / "new" / "results" / "s").iterdir()) == []  # the probe file is gone
    (tmp_path / "blocked").write_text("a file")
    bad = StudyContext("s", out_root=tmp_path / "blocked", verbose=False)
    with pytest.raises(InputValueError, match=r"^--out '.*blocked': cannot write the study folder"):
        bad.check_writable(option="--out")


def test_manifest_names_the_commit_the_study_began_with(tmp_path, monkeypatch):
    """A checkout that moves while a study runs (an editable install) is flagged, and the start commit kept."""
    import mimo_cmp.reporting as reporting

    monkeypatch.setattr(reporting, "git_commit", lambda path=None: "a" * 40)
    ctx = StudyContext(name="t", out_root=tmp_path, verbose=False)
    assert ctx.manifest()["git_commit"] == "a" * 40 and "warning" not in ctx.manifest()
    monkeypatch.setattr(reporting, "git_commit", lambda path=None: "b" * 40)
    m = ctx.manifest()
    assert m["git_commit"] == "a" * 40 and m["git_commit_at_end"] == "b" * 40
    assert "changed while the study ran" in m["warning"]
