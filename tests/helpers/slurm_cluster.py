"""A private one-node SLURM cluster for tests: munged, slurmctld and slurmd from Debian's slurm-wlm and munge
(scripts/bootstrap installs them), started as root with their own slurm.conf (via SLURM_CONF), munge socket,
pid, spool and state paths in a temporary folder, and stopped by PID."""

from __future__ import annotations

import os
import pwd
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

BINARIES = ("munged", "slurmctld", "slurmd", "sbatch", "squeue")


def missing_binaries() -> list[str]:
    return [b for b in BINARIES if shutil.which(b) is None and not Path(f"/usr/sbin/{b}").exists()]


def _which(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


def _wait_for(predicate, timeout: float, what: str) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if predicate():
            return
        time.sleep(0.3)
    raise RuntimeError(f"timed out waiting for {what}")


class Cluster:
    def __init__(self, root: Path, cpus: int | None = None):
        self.root = Path(root)
        self.cpus = cpus or os.cpu_count() or 1
        self.host = socket.gethostname()
        self.pids: list[int] = []
        self.conf = self.root / "slurm.conf"
        self.munge_socket = self.root / "munge" / "munge.socket"

    @property
    def env(self) -> dict[str, str]:
        return {"SLURM_CONF": str(self.conf)}

    def start(self) -> Cluster:
        munge_dir = self.root / "munge"
        munge_dir.mkdir(parents=True)
        munge = pwd.getpwnam("munge")
        os.chown(munge_dir, munge.pw_uid, munge.pw_gid)
        os.chmod(munge_dir, 0o755)
        os.chmod(self.root, 0o755)
        subprocess.run(["chown", "-R", "munge:munge", "/etc/munge"], check=True)
        subprocess.run(["runuser", "-u", "munge", "--", _which("munged"), f"--socket={self.munge_socket}",
                        f"--pid-file={munge_dir / 'munged.pid'}", f"--log-file={munge_dir / 'munged.log'}",
                        f"--seed-file={munge_dir / 'munged.seed'}", "--force"], check=True)
        _wait_for(lambda: (munge_dir / "munged.pid").is_file(), 20, "munged")
        self.pids.append(int((munge_dir / "munged.pid").read_text()))
        for name in ("spool", "state", "log"):
            (self.root / name).mkdir()
        self.conf.write_text("\n".join([
            "ClusterName=studytest",
            f"SlurmctldHost={self.host}",
            f"AuthInfo=socket={self.munge_socket}",
            "SlurmUser=root",
            "ProctrackType=proctrack/linuxproc",
            "TaskPlugin=task/none",
            "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_CPU",
            "AccountingStorageType=accounting_storage/none",
            "JobAcctGatherType=jobacct_gather/none",
            "MpiDefault=none",
            "ReturnToService=2",
            "SchedulerType=sched/backfill",
            "SlurmctldPort=16817",
            "SlurmdPort=16818",
            f"SlurmctldPidFile={self.root / 'slurmctld.pid'}",
            f"SlurmdPidFile={self.root / 'slurmd.pid'}",
            f"SlurmdSpoolDir={self.root / 'spool'}",
            f"StateSaveLocation={self.root / 'state'}",
            f"SlurmctldLogFile={self.root / 'log' / 'slurmctld.log'}",
            f"SlurmdLogFile={self.root / 'log' / 'slurmd.log'}",
            f"NodeName={self.host} CPUs={self.cpus} State=UNKNOWN",
            f"PartitionName=debug Nodes={self.host} Default=YES MaxTime=INFINITE State=UP",
            "",
        ]))
        env = {**os.environ, **self.env}
        subprocess.run([_which("slurmctld"), "-c"], env=env, check=True)  # -c: a fresh state, no old jobs
        _wait_for(lambda: (self.root / "slurmctld.pid").is_file(), 30, "slurmctld")
        self.pids.append(int((self.root / "slurmctld.pid").read_text()))
        subprocess.run([_which("slurmd")], env=env, check=True)
        _wait_for(lambda: (self.root / "slurmd.pid").is_file(), 30, "slurmd")
        self.pids.append(int((self.root / "slurmd.pid").read_text()))
        _wait_for(lambda: "idle" in subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True,
                                                    text=True).stdout, 60, "the node to be idle")
        return self

    def stop(self) -> None:
        for pid in reversed(self.pids):
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                continue
        for pid in self.pids:
            end = time.time() + 15
            while time.time() < end:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.2)
            else:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self.pids.clear()
