"""Where a job writes: a folder that is neither the current directory by accident nor outside
its sweep, and Hydra's record of the job (``.hydra/``) replaced only once the run is accepted.

Hydra writes ``config.yaml``, ``hydra.yaml`` and ``overrides.yaml`` before the job's function
runs, so a run refused at start (a busy folder, another config's checkpoint or summary, a config
error) would leave them describing the refused config. ``hydra.output_subdir``
(conf/config.yaml) stages them in ``.hydra.staged/``; :func:`accept_run` moves them to
``.hydra/`` when the run begins writing its outputs, and :func:`settle_hydra_files` drops what a
refused run staged, so the folder keeps the record of the run that wrote it.
"""

from __future__ import annotations

import os
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode

from rwdr.config import ConfigError

HYDRA_FILES = ("config.yaml", "hydra.yaml", "overrides.yaml")  # what Hydra writes per job
STAGED_SUFFIX = ".staged"  # hydra.output_subdir=<name>.staged: moved to <name> on acceptance
_accepted: set[Path] = set()  # run folders of this process whose run began writing outputs


def check_job_folder(run_dir: Path) -> None:
    """Refuse (:class:`ConfigError`) a run folder that is the current directory only because
    ``hydra.run.dir`` is empty, or a sweep job's folder that its ``hydra.sweep.subdir`` places
    outside ``hydra.sweep.dir`` (a value with ``../`` in Hydra's ``override_dirname``, or an
    absolute sub-folder)."""
    hydra = HydraConfig.get()
    if hydra.mode == RunMode.MULTIRUN:
        if not str(hydra.sweep.dir).strip():
            raise ConfigError(
                "hydra.sweep.dir is empty: the sweep's jobs would write into the current "
                f"directory {Path.cwd()}; give the sweep a folder (hydra.sweep.dir=...)"
            )
        # Hydra joins the two and normalises the path as text (os.path.abspath): so does this
        subdir = str(hydra.sweep.subdir)
        relative = os.path.normpath(subdir)
        if os.path.isabs(subdir) or relative == ".." or relative.startswith(f"..{os.sep}"):
            raise ConfigError(
                f"the job folder {run_dir} is outside hydra.sweep.dir: hydra.sweep.subdir "
                f"resolves to {subdir!r}; use a sub-folder pattern whose values cannot hold "
                "'../' (the default, rwdr_job_subdir, replaces '/' in values)"
            )
    elif not str(hydra.run.dir).strip():
        raise ConfigError(
            "hydra.run.dir is empty: the run would write into the current directory "
            f"{Path.cwd()}; give it a folder (hydra.run.dir=outputs/runs/<name>)"
        )


def _staging(run_dir: Path) -> tuple[Path, Path] | None:
    """(the staged folder, the folder it becomes), or None where Hydra writes in place."""
    if not HydraConfig.initialized():
        return None
    subdir = HydraConfig.get().output_subdir
    if subdir is None or not str(subdir).endswith(STAGED_SUFFIX):
        return None
    staged = Path(run_dir) / str(subdir)
    return staged, staged.with_name(staged.name.removesuffix(STAGED_SUFFIX))


def _install(staged: Path, final: Path) -> None:
    final.mkdir(exist_ok=True)
    for name in HYDRA_FILES:
        if (staged / name).exists():
            os.replace(staged / name, final / name)
    _remove_if_empty(staged)


def _drop(staged: Path) -> None:
    for name in HYDRA_FILES:
        (staged / name).unlink(missing_ok=True)
    _remove_if_empty(staged)


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:  # absent, or holding files that are not Hydra's: left as they are
        pass


def accept_run(run_dir: Path) -> None:
    """The run begins writing its outputs: Hydra's staged record of it replaces the folder's."""
    run_dir = Path(run_dir)
    _accepted.add(run_dir)
    staging = _staging(run_dir)
    if staging is not None:
        _install(*staging)


def run_accepted(run_dir: Path) -> bool:
    """Whether this job's run began writing its outputs (``accept_run``)."""
    return Path(run_dir) in _accepted


def settle_hydra_files(run_dir: Path, keep_if_none: bool = True) -> None:
    """The job ends: what Hydra staged for a run that was not accepted is dropped, except in
    a folder with no record yet when ``keep_if_none`` (a sweep job refused for its config is
    still listed by rwdr.report, with its overrides)."""
    run_dir = Path(run_dir)
    _accepted.discard(run_dir)
    staging = _staging(run_dir)
    if staging is None or not staging[0].exists():
        return
    staged, final = staging
    if keep_if_none and not final.exists():
        _install(staged, final)
    else:
        _drop(staged)
