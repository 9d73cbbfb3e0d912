"""Study outputs: tables (CSV + Markdown), figures (PNG) and the manifest.

Every study writes into ``OUT/NAME/`` through a :class:`StudyContext`, which
also records what is needed to trace each number back to one command:
package version, git commit, Python and library versions, parameters, seeds
and solver settings (``manifest.json``).

A rerun into the same folder
----------------------------
A folder holds the output of one run: every file in it was written by the command its
``manifest.json`` records. When a study is run again into the same ``OUT/NAME/`` and
writes fewer files (``--no-robustness``, another ``--controllers``), the files the
previous run wrote and this one did not are **removed** when the new manifest is
written, and listed in it under ``removed_stale_files`` (with the previous command
under ``previous_run``). They are removed rather than moved aside or merely listed,
because a stale ``robustness_summary.csv`` next to fresh tables reads as a result of
the new command, and a moved copy would sit in the results tree without a manifest of
its own; the previous command, recorded in the new manifest, regenerates them.

Only what the previous manifest listed is removed. Files no manifest listed (a user's
own notes, or the output of a run that failed before writing its manifest) are left
alone and listed under ``unlisted_files``; caches keyed by their inputs (names ending
in one of :data:`CACHE_SUFFIXES`, e.g. ``time_optimal_cache.json``) are kept and listed
under ``kept_caches`` when this run did not use them. When a run starts
(:meth:`StudyContext.start`) the previous manifest is set aside as
``.previous_manifest.json``, so that a run that fails leaves no manifest describing
files it did not write; the next successful run reads it and removes it.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

#: name of the manifest of a study folder, and of the previous run's manifest while a run is going
MANIFEST = "manifest.json"
PREVIOUS_MANIFEST = ".previous_manifest.json"
#: files with these name endings are caches keyed by their inputs: never removed as stale
CACHE_SUFFIXES = ("_cache.json",)

#: libraries whose versions go into every manifest (if installed)
TRACKED_LIBRARIES = ("numpy", "scipy", "control", "casadi", "matplotlib", "pandas", "osqp", "cvxpy", "joblib", "dask")


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (set, frozenset)):
        return sorted(_jsonable(x) for x in v)
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else str(f)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, Path):
        return str(v)
    if hasattr(v, "to_dict"):
        return _jsonable(v.to_dict())
    return v


def git_commit(path=None) -> str | None:
    """Commit of the git checkout holding ``path``, with ``+dirty`` if modified.

    Default: the checkout holding this package (an editable install), else the
    current working directory (a regular install run from a checkout).
    """
    if path is None:
        return git_commit(Path(__file__)) or git_commit(Path.cwd())
    p = Path(path).resolve()
    where = p if p.is_dir() else p.parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10)
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=where,
                               capture_output=True, text=True, timeout=10)
        return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def library_versions() -> dict:
    """Installed versions of the libraries in :data:`TRACKED_LIBRARIES` (missing ones left out)."""
    out = {}
    for name in TRACKED_LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def markdown_table(df, *, floatfmt="{:.4g}") -> str:
    """A pandas DataFrame as a GitHub Markdown table (no extra dependency)."""
    cols = [str(c) for c in df.columns]

    def fmt(v):
        if isinstance(v, (bool, np.bool_)):
            return "yes" if v else "no"
        if isinstance(v, (float, np.floating)):
            return floatfmt.format(v) if math.isfinite(v) else str(v)
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(fmt(v) for v in row) + " |")
    return "\n".join(lines) + "\n"


@dataclass
class StudyContext:
    """Where a study writes, and what it records for the manifest.

    Parameters
    ----------
    name : str
        Study name (the subfolder of ``out_root``).
    out_root : Path
        Results folder; the study writes into ``out_root / name``.
    seed : int
        Base seed of the study.
    quick : bool
        Reduced run (fewer points), used by the tests.
    verbose : bool
        Print tables and progress.
    """

    name: str
    out_root: Path = Path("results")
    seed: int = 0
    quick: bool = False
    verbose: bool = True
    argv: list = field(default_factory=lambda: list(sys.argv))
    records: dict = field(default_factory=dict)
    files: list = field(default_factory=list)
    _t0: float = field(default_factory=time.perf_counter)
    _previous: dict | None = field(default=None, repr=False)
    #: the commit when the study began: the code that ran (an editable install reads the checkout)
    _commit0: str | None = field(default_factory=lambda: git_commit(), repr=False)

    @property
    def out_dir(self) -> Path:
        d = Path(self.out_root) / self.name
        d.mkdir(parents=True, exist_ok=True)
        return d

    def check_writable(self, *, option: str = "out_root") -> Path:
        """Make sure the study folder can be created and written, before anything long runs.

        Creates ``out_root / name`` and writes (and removes) a small probe file in it.

        Parameters
        ----------
        option : str
            How the folder is named in the message (the command line passes ``"--out"``).

        Returns
        -------
        Path
            The study folder.

        Raises
        ------
        ValueError
            The folder cannot be created (a file is in the way, no permission) or written
            (an :class:`~mimo_cmp.validation.InputValueError` naming ``option`` and the path).
        """
        from mimo_cmp import validation

        d = Path(self.out_root) / self.name
        try:
            d.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=d, prefix=".write_test_", delete=True) as fh:
                fh.write(b"ok")
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
            raise validation.InputValueError(f"{option} {str(self.out_root)!r}: cannot write the study folder "
                                             f"{str(d)!r}: {reason}{where}") from None
        return d

    def start(self) -> None:
        """Begin a run into the study folder: set the previous run's manifest aside (module docstring).

        Called by the command line before the study runs. Without it, :meth:`write_manifest`
        reads the previous manifest itself just before replacing it.
        """
        self._previous = self._read_previous(set_aside=True)

    def _read_previous(self, *, set_aside: bool) -> dict:
        d = Path(self.out_root) / self.name
        prev = {"files": set(), "command": None, "git_commit": None}
        for path in (d / PREVIOUS_MANIFEST, d / MANIFEST):
            if not path.is_file():
                continue
            try:
                m = json.loads(path.read_text())
            except (OSError, ValueError):  # unreadable: nothing of it is trusted, nothing removed
                continue
            if not isinstance(m, dict) or m.get("study") not in (None, self.name):
                continue
            files = m.get("files") or []
            prev["files"] |= {f for f in files if isinstance(f, str) and f == Path(f).name}
            prev["command"] = m.get("command", prev["command"])
            prev["git_commit"] = m.get("git_commit", prev["git_commit"])
        if set_aside and (d / MANIFEST).is_file():
            os.replace(d / MANIFEST, d / PREVIOUS_MANIFEST)
        return prev

    def _tidy(self) -> dict:
        """Remove what the previous run wrote and this one did not; what the manifest says about it."""
        d = Path(self.out_root) / self.name
        prev = self._previous if self._previous is not None else self._read_previous(set_aside=False)
        current = set(self.files) | {MANIFEST}
        removed, kept = [], []
        for f in sorted(prev["files"] - current):
            path = d / f
            if not path.is_file():
                continue
            if f.endswith(CACHE_SUFFIXES):
                kept.append(f)
                continue
            path.unlink()
            removed.append(f)
        (d / PREVIOUS_MANIFEST).unlink(missing_ok=True)
        unlisted = sorted(p.name for p in d.iterdir() if p.is_file() and not p.name.startswith(".")
                          and p.name not in current and p.name not in kept and p.name not in removed)
        out = {"removed_stale_files": removed, "kept_caches": kept, "unlisted_files": unlisted}
        if prev["command"] is not None:
            out["previous_run"] = {"command": prev["command"], "git_commit": prev["git_commit"]}
        return out

    def log(self, msg: str = "") -> None:
        """Print (when verbose)."""
        if self.verbose:
            print(msg, flush=True)

    def progress(self, k: int, n: int, what: str = "") -> None:
        """Report progress ``k`` of ``n`` (when verbose): in place on a terminal, every 10 % otherwise."""
        if not self.verbose:
            return
        if sys.stdout.isatty():
            print(f"\r  [{self.name}] {what} {k}/{n}", end="\n" if k >= n else "", flush=True)
        elif k >= n or k == 1 or (n >= 10 and k % max(1, n // 10) == 0):
            print(f"  [{self.name}] {what} {k}/{n}", flush=True)

    def record(self, **entries) -> None:
        """Add entries (parameters, seeds, solver settings) to the manifest."""
        self.records.update(_jsonable(entries))

    def write_table(self, stem: str, df, *, title: str | None = None, floatfmt="{:.4g}", echo=True) -> Path:
        """Write ``stem.csv`` (full precision) and ``stem.md``; print the Markdown when verbose."""
        csv = self.out_dir / f"{stem}.csv"
        df.to_csv(csv, index=False, float_format="%.10g")
        md = markdown_table(df, floatfmt=floatfmt)
        if title:
            md = f"### {title}\n\n" + md
        (self.out_dir / f"{stem}.md").write_text(md)
        self.files += [csv.name, f"{stem}.md"]
        if echo:
            self.log(md)
        return csv

    def save_figure(self, fig, stem: str) -> Path:
        """Save a matplotlib figure as ``stem.png`` and close it."""
        import matplotlib.pyplot as plt

        path = self.out_dir / f"{stem}.png"
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        self.files.append(path.name)
        return path

    def write_text(self, name: str, text: str) -> Path:
        """Write a text file into the study folder."""
        path = self.out_dir / name
        path.write_text(text)
        self.files.append(name)
        return path

    def manifest(self) -> dict:
        """The manifest as a dictionary."""
        from mimo_cmp import __version__

        now = git_commit()
        changed = {} if now == self._commit0 else {
            "git_commit_at_end": now,
            "warning": "the checkout changed while the study ran: the numbers come from the code of git_commit "
                       "(modules are imported at the start; a module imported later may come from the newer code)"}
        return {
            "study": self.name,
            "package": "mimo_cmp",
            "version": __version__,
            "git_commit": self._commit0,
            **changed,
            "command": self.argv,
            "seed": self.seed,
            "quick": self.quick,
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "libraries": library_versions(),
            "parameters": self.records,
            "files": sorted(set(self.files)),
            "wall_time_s": round(time.perf_counter() - self._t0, 3),
        }

    def write_manifest(self) -> Path:
        """Write ``manifest.json``, after removing the previous run's stale files (module docstring)."""
        path = self.out_dir / MANIFEST
        manifest = self.manifest()
        manifest.update(self._tidy())
        path.write_text(json.dumps(_jsonable(manifest), indent=2, sort_keys=False) + "\n")
        self._previous = {"files": set(self.files), "command": self.argv, "git_commit": manifest["git_commit"]}
        return path
