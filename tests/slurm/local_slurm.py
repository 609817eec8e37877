"""A throw-away one-node SLURM cluster (munged, slurmctld, slurmd) for tests, without systemd.

Needs root on Debian (apt-get installs the daemons if they are missing). Every daemon runs in
the foreground as a child of this process, so it is stopped by its PID; all state (config,
spool, logs) lives in one temporary directory that `stop()` removes.

    cluster = LocalSlurm.start()
    try:
        subprocess.run(["sbatch", ...], env=cluster.env)
    finally:
        leftovers = cluster.stop()   # PIDs of slurm/munge processes still alive (should be [])

Also usable by hand: `python tests/slurm/local_slurm.py` starts a cluster, prints its
SLURM_CONF and waits for Ctrl-C.
"""

from __future__ import annotations

import os
import pwd
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
PACKAGES = ["slurmctld", "slurmd", "slurm-client", "munge"]
BINARIES = ["munged", "munge", "unmunge", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo",
            "scontrol", "scancel", "srun"]
DAEMONS = {"munged", "slurmctld", "slurmd", "slurmstepd"}
MUNGE_KEY = Path("/etc/munge/munge.key")
MUNGE_RUN = Path("/run/munge")
# The slurm-jobstep plugin drops SLURM_* (SLURM_CONF too) before its srun inside a job, so srun
# reads the default config path: while the cluster is up that is a symlink to our slurm.conf.
SYSTEM_CONF = Path("/etc/slurm/slurm.conf")
PARTITION = "semval"


class ClusterError(RuntimeError):
    pass


def unavailable_reason() -> str | None:
    """Why a local cluster cannot be started here, or None if it can."""
    if os.geteuid() != 0:
        return "needs root (starts munged/slurmctld/slurmd and may apt-get install them)"
    if not Path("/etc/debian_version").exists() or shutil.which("apt-get") is None:
        return "needs Debian with apt-get (installs slurmctld slurmd slurm-client munge)"
    if (SYSTEM_CONF.exists() or SYSTEM_CONF.is_symlink()) and not _is_ours(SYSTEM_CONF):
        return f"{SYSTEM_CONF} exists: this machine has a configured SLURM, which the test leaves alone"
    return None


def _is_ours(path: Path) -> bool:
    """Is ``path`` a symlink made by LocalSlurm (into a semval-slurm-* temp dir)?"""
    return path.is_symlink() and Path(os.readlink(path)).parent.name.startswith("semval-slurm-")


def _run(cmd, timeout=30, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kwargs)


def ensure_installed(timeout: float = 600) -> None:
    """apt-get install the SLURM and munge packages if a binary is missing (update on failure)."""
    if all(shutil.which(b) for b in BINARIES):
        return
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "-q", *PACKAGES]
    out = _run(install, timeout=timeout, env=env)
    if out.returncode != 0:
        update = _run(["apt-get", "update", "-q"], timeout=timeout, env=env)
        if update.returncode != 0:
            raise ClusterError(f"apt-get update failed:\n{update.stderr[-2000:]}")
        out = _run(install, timeout=timeout, env=env)
    missing = [b for b in BINARIES if not shutil.which(b)]
    if out.returncode != 0 or missing:
        raise ClusterError(f"apt-get install {' '.join(PACKAGES)} failed (missing {missing}):\n"
                           f"{out.stderr[-2000:]}")


def daemon_pids() -> dict[int, str]:
    """PID -> name of every munge/slurm daemon process on the machine."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            comm = (entry / "comm").read_text().strip()
        except OSError:
            continue
        if comm in DAEMONS:
            found[int(entry.name)] = comm
    return found


def pids_mentioning(text: str) -> list[int]:
    """PIDs (other than ours) whose command line mentions ``text`` (e.g. a temp dir)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline:
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except OSError:
        return False


def _wait_until(predicate, timeout: float, what: str, interval: float = 0.3):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        result = predicate()
        if result:
            return result
        time.sleep(interval)
    raise ClusterError(f"timed out after {timeout:.0f} s waiting for {what}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def node_line(memory_fraction: float = 0.9) -> tuple[str, str]:
    """(NodeName=... line of `slurmd -C` with RealMemory trimmed, node name)."""
    out = _run(["slurmd", "-C"])
    if out.returncode != 0:
        raise ClusterError(f"slurmd -C failed: {out.stderr}")
    line = next(l for l in out.stdout.splitlines() if l.startswith("NodeName="))
    fields = []
    for item in line.split():
        key, _, value = item.partition("=")
        if key == "RealMemory":
            value = str(int(int(value) * memory_fraction))
        fields.append(f"{key}={value}")
    return " ".join(fields), fields[0].split("=", 1)[1]


def munge_works(env=None) -> bool:
    try:
        cred = _run(["munge", "-n"], timeout=10, env=env)
        if cred.returncode != 0:
            return False
        return _run(["unmunge"], timeout=10, input=cred.stdout, env=env).returncode == 0
    except subprocess.TimeoutExpired:
        return False


@dataclass
class LocalSlurm:
    state: Path
    env: dict
    partition: str = PARTITION
    procs: dict = field(default_factory=dict)     # name -> Popen, the daemons we started
    before: dict = field(default_factory=dict)    # daemon PIDs that existed before us
    linked_conf: bool = False                     # we made SYSTEM_CONF

    @classmethod
    def start(cls, timeout: float = 60) -> LocalSlurm:
        ensure_installed()
        state = Path(tempfile.mkdtemp(prefix="semval-slurm-"))
        os.chmod(state, 0o755)
        env = {**os.environ, "SLURM_CONF": str(state / "slurm.conf")}
        for var in [v for v in env if v.startswith(("SLURM_", "SBATCH_", "SRUN_")) and v != "SLURM_CONF"]:
            del env[var]
        cluster = cls(state=state, env=env, before=daemon_pids())
        try:
            cluster._start_munge(timeout)
            cluster._write_conf()
            cluster._start_slurm(timeout)
        except BaseException:
            cluster.stop()
            raise
        return cluster

    # -- munge ------------------------------------------------------------------------------
    def _start_munge(self, timeout: float) -> None:
        munge = pwd.getpwnam("munge")
        if not MUNGE_KEY.exists():
            MUNGE_KEY.parent.mkdir(mode=0o700, exist_ok=True)
            os.chown(MUNGE_KEY.parent, munge.pw_uid, munge.pw_gid)
            MUNGE_KEY.write_bytes(os.urandom(1024))
            os.chmod(MUNGE_KEY, 0o400)
            os.chown(MUNGE_KEY, munge.pw_uid, munge.pw_gid)
        MUNGE_RUN.mkdir(mode=0o755, exist_ok=True)
        os.chown(MUNGE_RUN, munge.pw_uid, munge.pw_gid)
        if munge_works():
            return  # a munged is already serving this machine: use it, and leave it running
        log = open(self.state / "munged.out", "wb")
        self.procs["munged"] = subprocess.Popen(
            ["munged", "--foreground", "--force"],
            user=munge.pw_uid, group=munge.pw_gid, extra_groups=[], stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True)
        self._wait_alive("munged", lambda: munge_works(), timeout)

    # -- slurm ------------------------------------------------------------------------------
    def _write_conf(self) -> None:
        node, nodename = node_line()
        host = socket.gethostname().split(".")[0]
        for sub in ("ctld", "spool"):
            (self.state / sub).mkdir()
        text = (HERE / "slurm.conf.in").read_text().format(
            host=host, ctld_port=_free_port(), slurmd_port=_free_port(), state=self.state,
            node=node, nodename=nodename, partition=self.partition)
        (self.state / "slurm.conf").write_text(text)
        if SYSTEM_CONF.is_symlink() and _is_ours(SYSTEM_CONF) and not SYSTEM_CONF.exists():
            SYSTEM_CONF.unlink()  # left by a run that was killed
        if SYSTEM_CONF.exists() or SYSTEM_CONF.is_symlink():
            raise ClusterError(f"{SYSTEM_CONF} exists (another SLURM config); not touching it")
        SYSTEM_CONF.parent.mkdir(parents=True, exist_ok=True)
        SYSTEM_CONF.symlink_to(self.state / "slurm.conf")
        self.linked_conf = True

    def _start_slurm(self, timeout: float) -> None:
        conf = str(self.state / "slurm.conf")
        for name, cmd in (("slurmctld", ["slurmctld", "-D", "-i", "-f", conf]),
                          ("slurmd", ["slurmd", "-D", "-f", conf])):
            log = open(self.state / f"{name}.out", "wb")
            self.procs[name] = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                                start_new_session=True)
            if name == "slurmctld":
                self._wait_alive(name, lambda: _run(["scontrol", "ping"], env=self.env).returncode == 0
                                 and "UP" in _run(["scontrol", "ping"], env=self.env).stdout, timeout)
        self._wait_alive("slurmd", lambda: self.node_state().startswith("idle"), timeout)

    def _wait_alive(self, name: str, ready, timeout: float) -> None:
        def check():
            if self.procs[name].poll() is not None:
                raise ClusterError(f"{name} exited with {self.procs[name].returncode}:\n{self.logs()}")
            return ready()
        try:
            _wait_until(check, timeout, f"{name} to come up")
        except ClusterError as e:
            raise ClusterError(f"{e}\n{self.logs()}") from None

    def node_state(self) -> str:
        out = _run(["sinfo", "-h", "-N", "-o", "%T"], env=self.env)
        return out.stdout.strip() if out.returncode == 0 else ""

    def logs(self, tail: int = 3000) -> str:
        parts = []
        for path in sorted(self.state.glob("*.log")) + sorted(self.state.glob("*.out")):
            parts.append(f"--- {path.name}\n{path.read_text(errors='replace')[-tail:]}")
        return "\n".join(parts)

    def completed_jobs(self) -> list[dict]:
        """Records of finished jobs from the jobcomp/filetxt log (one dict per job)."""
        path = self.state / "jobcomp.log"
        if not path.exists():
            return []
        jobs = []
        for line in path.read_text().splitlines():
            jobs.append(dict(item.split("=", 1) for item in line.split() if "=" in item))
        return jobs

    # -- teardown ---------------------------------------------------------------------------
    def stop(self, timeout: float = 30) -> list[int]:
        """Cancel jobs, stop our daemons by PID, remove the state dir.

        Returns the PIDs of munge/slurm processes (or processes mentioning the state dir) that
        did not exist before start() and are still alive afterwards; they are SIGKILLed.
        """
        if "slurmctld" in self.procs and self.procs["slurmctld"].poll() is None:
            try:
                _run(["scancel", "--full", "--user", "root"], env=self.env, timeout=15)
                _wait_until(lambda: _run(["squeue", "-h", "-t", "PD,R,CG,CF,S"], env=self.env,
                                         timeout=10).stdout.strip() == "", 20, "jobs to end")
            except (ClusterError, subprocess.TimeoutExpired):
                pass
        for name in ("slurmd", "slurmctld", "munged"):  # clients before servers
            proc = self.procs.get(name)
            if proc is None or proc.poll() is not None:
                continue
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        # slurmstepd forks off slurmd; give any to-be-reaped step a moment, then collect leftovers.
        leftovers = []
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            leftovers = sorted((set(daemon_pids()) - set(self.before)) | set(pids_mentioning(str(self.state))))
            leftovers = [p for p in leftovers if _alive(p)]
            if not leftovers:
                break
            time.sleep(0.5)
        for pid in leftovers:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.linked_conf and _is_ours(SYSTEM_CONF):
            SYSTEM_CONF.unlink()
        shutil.rmtree(self.state, ignore_errors=True)
        return leftovers


if __name__ == "__main__":
    reason = unavailable_reason()
    if reason:
        raise SystemExit(f"cannot start a local SLURM: {reason}")
    cluster = LocalSlurm.start()
    print(f"export SLURM_CONF={cluster.env['SLURM_CONF']}   (partition {cluster.partition}); Ctrl-C stops")
    try:
        signal.pause()
    except KeyboardInterrupt:
        pass
    finally:
        print("leftover processes:", cluster.stop())
