"""``mcalflow run --cluster cluster.yaml``: SLURM/PBS clusters through dask-jobqueue.

No batch system here: the job scripts are built from the shipped YAML files
(``cluster.job_script()``), and one run goes through a stand-in ``sbatch`` that starts
the job script as a local process, so the whole path (YAML, TLS, scale, run, cancel)
runs on loopback.
"""

from __future__ import annotations

import contextlib
import copy
import os
import shlex
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import dask
import pytest

from mcalflow.cli import build_parser, main
from mcalflow.pipeline.cluster import (
    HOUSEKEEPING,
    WORKER_MALLOC_ENV,
    ClusterConfigError,
    cluster_options,
)

pytest.importorskip("dask_jobqueue")

from mcalflow.pipeline.jobqueue import (  # noqa: E402
    load_cluster_config,
    make_cluster,
    start_cluster,
)

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SLURM_YAML = DEPLOY / "slurm" / "cluster.yaml"
PBS_YAML = DEPLOY / "pbs" / "cluster.yaml"


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    """dask-jobqueue creates log_directory on construction: not in the checkout."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # shared_temp_directory ~/...


def _job_script(path: Path) -> str:
    config = load_cluster_config(str(path))
    options = {**config.kwargs["scheduler_options"], "host": "127.0.0.1"}
    cluster = make_cluster(config, scheduler_options=options)
    try:
        assert cluster.scheduler_address.startswith("tls://127.0.0.1:")
        return cluster.job_script()
    finally:
        cluster.close()


def _pre_spawn_environ(script: str) -> dict:
    """The nanny environment that the job script's export gives Dask's config."""
    for line in script.splitlines():
        if line.startswith("export DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON="):
            name, value = shlex.split(line)[1].split("=", 1)
            merged = dask.config.update(copy.deepcopy(dask.config.config),
                                        dask.config.collect_env({name: value}))
            return dask.config.get("distributed.nanny.pre-spawn-environ", config=merged)
    raise AssertionError("no pre-spawn-environ export in the job script")


def _exported_config(script: str, keys) -> dict:
    """The values of Dask configuration ``keys`` that the script's exports give a worker
    whose environment sets none of them (``${VAR:-default}`` taken as the default)."""
    exports = {}
    for line in script.splitlines():
        if line.startswith("export DASK_") and "PRE_SPAWN" not in line:
            name, value = shlex.split(line)[1].split("=", 1)
            exports[name] = value.split(":-", 1)[1].rstrip("}") if ":-" in value else value
    merged = dask.config.update(copy.deepcopy(dask.config.config),
                                dask.config.collect_env(exports))
    return {k: dask.config.get(k, config=merged) for k in keys}


def _worker_command(script: str) -> list[str]:
    [line] = [ln for ln in script.splitlines() if "distributed.cli.dask_worker" in ln]
    return shlex.split(line)


def _option(command: list[str], name: str) -> str:
    return command[command.index(name) + 1]


@pytest.mark.parametrize("path", [SLURM_YAML, PBS_YAML], ids=["slurm", "pbs"])
def test_shipped_yaml_job_script(path):
    script = _job_script(path)
    command = _worker_command(script)
    assert command[1:3] == ["-m", "distributed.cli.dask_worker"]
    assert command[3].startswith("tls://127.0.0.1:")
    assert _option(command, "--nthreads") == "1"  # single-threaded workers
    assert _option(command, "--nworkers") == "32"  # processes = cores
    assert _option(command, "--memory-limit") == "1.86GiB"  # 64GB / 32
    assert _option(command, "--dashboard-address") == "127.0.0.1:0"
    for flag in ("--tls-ca-file", "--tls-cert", "--tls-key"):
        assert _option(command, flag).startswith("~/.cache/mcalflow/jobqueue/")
    assert _option(command, "--local-directory") == "${TMPDIR:-/tmp}"
    environ = _pre_spawn_environ(script)
    for name, value in WORKER_MALLOC_ENV.items():
        assert environ[name] == value
    assert environ["OMP_NUM_THREADS"] == 1
    assert _exported_config(script, HOUSEKEEPING) == HOUSEKEEPING
    if path == SLURM_YAML:
        assert "#SBATCH --cpus-per-task=32" in script
        assert "#SBATCH --mem=60G" in script
        assert "#SBATCH -t 04:00:00" in script
        assert "#SBATCH -J mcalflow-worker" in script
    else:
        assert "#PBS -l select=1:ncpus=32:mem=64GB" in script
        assert "#PBS -l walltime=04:00:00" in script
        assert "#PBS -N mcalflow-worker" in script


def test_worker_certificates_are_private_and_removed(tmp_path):
    config = load_cluster_config(str(SLURM_YAML))
    cluster = make_cluster(config, scheduler_options={"host": "127.0.0.1",
                                                      "dashboard_address": "127.0.0.1:0"})
    folder = tmp_path / "home" / ".cache" / "mcalflow" / "jobqueue"
    try:
        files = list(folder.iterdir())
        assert len(files) == 3  # CA, certificate, key for the workers
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
        assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in files)
    finally:
        cluster.close()
        del cluster
    import gc

    gc.collect()
    assert list(folder.iterdir()) == []


def test_scale_description():
    assert load_cluster_config(str(SLURM_YAML)).describe_scale() == \
        "4 slurm jobs of 32 workers"
    assert load_cluster_config(str(PBS_YAML)).describe_scale() == "3 pbs jobs of 32 workers"


def _write(tmp_path, text: str) -> str:
    path = tmp_path / "cluster.yaml"
    path.write_text(textwrap.dedent(text))
    return str(path)


GOOD = "kind: slurm\ncores: 4\nmemory: 8GB\n"


@pytest.mark.parametrize("text, words", [
    ("kind: slurm\ncores: [4\n", "not valid YAML at line"),
    ("- slurm\n", "expected a mapping"),
    ("cores: 4\nmemory: 8GB\n", "kind must be one of slurm, pbs"),
    ("kind: lsf\ncores: 4\nmemory: 8GB\n", "kind must be one of slurm, pbs, got 'lsf'"),
    (GOOD + "coress: 4\n", "unknown SLURMCluster option 'coress' (did you mean cores?)"),
    (GOOD + "resource_spec: x\n", "unknown SLURMCluster option 'resource_spec'"),
    (GOOD + "processes: 2\n", "must be equal"),
    ("kind: slurm\nmemory: 8GB\n", "cores (cores per job) is required"),
    ("kind: slurm\ncores: 4\n", "memory (memory per job"),
    (GOOD + "n_workers: 3\n", "write jobs: N or workers: N instead of n_workers"),
    (GOOD + "dashboard-address: ':8787'\n", "scheduler_options: {dashboard_address"),
    (GOOD + "jobs: 2\nworkers: 8\n", "give one of jobs, workers and adapt"),
    (GOOD + "jobs: 0\n", "jobs must be a positive integer"),
    (GOOD + "adapt: {maximum_jobs: 2, most: 3}\n", "adapt must be a mapping of"),
    (GOOD + "tls: yes-please\n", "tls must be true, false or a mapping"),
    (GOOD + "tls: {ca_file: /nonexistent/ca.pem, cert: /nonexistent/c.pem}\n",
     "TLS ca_file not found: /nonexistent/ca.pem"),
    (GOOD + "cores_per_job: 3\ncores-per-job: 3\n", "given twice"),
    ("kind: slurm\ncores: 4\nmemory: lots\n", "SLURMCluster refused the options"),
])
def test_bad_files_are_one_line_errors(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(ClusterConfigError) as exc:
        config = load_cluster_config(path)
        options = {**config.kwargs["scheduler_options"], "host": "127.0.0.1"}
        make_cluster(config, scheduler_options=options).close()
    message = str(exc.value)
    assert "\n" not in message
    assert message.startswith(path)
    assert words in message


def test_missing_file_is_one_line(tmp_path):
    with pytest.raises(ClusterConfigError, match="cannot read the cluster file .*missing"):
        load_cluster_config(str(tmp_path / "missing.yaml"))


def test_bad_file_through_the_cli_is_one_error_line(tmp_path, capsys, noisy_meds):
    meds = noisy_meds(4)
    path = _write(tmp_path, GOOD + "coress: 4\n")
    rc = main(["run", meds, "--out", str(tmp_path / "run"), "--no-progress",
               "--cluster", path])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err == [f"mcalflow run: error: {path}: unknown SLURMCluster option 'coress' "
                   f"(did you mean cores?)"]


@pytest.mark.parametrize("other", [["--workers", "3"], ["--scheduler", "tcp://127.0.0.1:1"]])
def test_cluster_excludes_workers_and_scheduler(other, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["run", "x.fits", "--out", "o", "--cluster", "c.yaml", *other])
    assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_cluster_refuses_tls_and_dashboard_options(tmp_path):
    path = _write(tmp_path, GOOD)
    for extra in (["--tls-cert", "c.pem"], ["--dashboard-address", "127.0.0.1:0"]):
        args = build_parser().parse_args(["run", "x.fits", "--out", "o", "--cluster", path,
                                          *extra])
        with pytest.raises(ClusterConfigError, match="set tls: and scheduler_options:"):
            cluster_options(args)
    args = build_parser().parse_args(["run", "x.fits", "--out", "o", "--cluster", path])
    assert cluster_options(args)["jobqueue"].kwargs["processes"] == 4


def test_missing_submit_command(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    config = load_cluster_config(_write(tmp_path, GOOD))
    with pytest.raises(ClusterConfigError, match="sbatch, which is not on the PATH"):
        start_cluster(config)


def test_tls_false_warns(tmp_path):
    config = load_cluster_config(_write(tmp_path, GOOD + "tls: false\n"))
    assert any("TLS off" in w for w in config.warnings)
    assert "shared_temp_directory" not in config.kwargs


#: stand-ins for sbatch and scancel: the job script runs as a local process group, and
#: the "job id" is its process id
FAKE_SBATCH = """#!/usr/bin/env bash
# like sbatch, keep a copy of the script: dask-jobqueue deletes its file on return
script=$(mktemp "$MCALFLOW_FAKE_JOBS/job.XXXXXX")
cp "$1" "$script"
setsid bash "$script" > "$script.log" 2>&1 < /dev/null &
echo $! >> "$MCALFLOW_FAKE_JOBS/pids"
echo "Submitted batch job $!"
"""
FAKE_SCANCEL = """#!/usr/bin/env bash
for pid in "$@"; do kill -TERM -- "-$pid" 2>/dev/null || true; done
"""


def _alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_run_on_a_stand_in_slurm(tmp_path, noisy_meds):
    """The whole path: YAML, temporary TLS, scale, measure, cancel the jobs."""
    bin_dir, jobs = tmp_path / "bin", tmp_path / "jobs"
    bin_dir.mkdir()
    jobs.mkdir()
    for name, text in (("sbatch", FAKE_SBATCH), ("scancel", FAKE_SCANCEL)):
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
           "MCALFLOW_FAKE_JOBS": str(jobs)}
    meds = noisy_meds(8)
    path = _write(tmp_path, """\
        kind: slurm
        jobs: 1
        cores: 1
        memory: 2GB
        interface: lo
        death_timeout: 20
        log_directory: logs
        """)
    argv = [sys.executable, "-m", "mcalflow.cli", "run", meds, "--out", str(tmp_path / "run"),
            "--no-progress", "--cluster", path, "--batch-size", "4", "--npatch", "2"]
    cancelled = []
    try:
        proc = subprocess.run(argv, env=env, cwd=tmp_path, capture_output=True, text=True,
                              timeout=240)
    finally:  # whatever happened, no worker outlives the test
        pids = (jobs / "pids").read_text().split() if (jobs / "pids").exists() else []
        deadline = time.monotonic() + 20
        for pid in map(int, pids):
            while _alive(pid) and time.monotonic() < deadline:  # scancel at the end
                time.sleep(0.2)
            cancelled.append(not _alive(pid))
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
    logs = "".join(p.read_text() for p in jobs.glob("*.log"))
    assert proc.returncode == 0, proc.stderr + logs
    assert "1 slurm jobs of 1 workers requested; scheduler tls://127.0.0.1:" in proc.stdout
    assert "8 objects" in proc.stdout
    assert cancelled == [True]  # the run cancelled its job when it ended
    assert len(list((tmp_path / "run" / "catalog").glob("*.parquet"))) == 2
