"""rwdr's launcher where Hydra 1.3 accepts one: a launcher's ``_target_`` must lie in the
``hydra_plugins`` package. The implementation, and why a job's death fails only that job, is
:mod:`rwdr.launcher`."""

from rwdr.launcher import ProcessLauncher as _ProcessLauncher


class ProcessLauncher(_ProcessLauncher):
    """``hydra/launcher=parallel`` and ``serial``: one process per job (:mod:`rwdr.launcher`)."""
