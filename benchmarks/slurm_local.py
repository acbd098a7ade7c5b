"""A single-node SLURM cluster on localhost, for testing run_grid.py's job arrays.

    with local_slurm(tmp_dir) as env:      # env: os.environ plus SLURM_CONF
        subprocess.run(["sbatch", script], env=env)

Needs Debian's slurm-wlm (slurmctld, slurmd, sbatch) and munge; run as root (CI and the dev
machines are). Everything it writes (config, state, logs, the munge key and socket) stays in
the given folder; the daemons are stopped on exit.
"""
import contextlib
import os
import shutil
import socket
import subprocess
import time


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout, what):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.5)
    raise RuntimeError(f"local SLURM: {what} did not come up within {timeout} s")


@contextlib.contextmanager
def local_slurm(folder, cpus=None, memory_mb=2000):
    folder = os.path.abspath(folder)
    for sub in ("state", "spool", "log", "munge"):
        os.makedirs(os.path.join(folder, sub), exist_ok=True)
    cpus = cpus or os.cpu_count() or 1
    key = os.path.join(folder, "munge", "munge.key")
    with open(key, "wb") as f:
        f.write(os.urandom(1024))
    os.chmod(key, 0o400)
    munge_socket = os.path.join(folder, "munge", "munge.socket")
    conf = os.path.join(folder, "slurm.conf")
    with open(conf, "w") as f:
        f.write(f"""ClusterName=local
SlurmctldHost=localhost(127.0.0.1)
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={munge_socket}
CredType=cred/munge
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/slurmctld.pid
SlurmdPidFile={folder}/slurmd.pid
SlurmctldLogFile={folder}/log/slurmctld.log
SlurmdLogFile={folder}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
NodeName=localhost NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory_mb} State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
""")
    env = dict(os.environ, SLURM_CONF=conf)
    procs = []
    try:
        procs.append(subprocess.Popen(
            [shutil.which("munged") or "/usr/sbin/munged", "--foreground", "--force", f"--key-file={key}",
             f"--socket={munge_socket}", f"--pid-file={folder}/munge/munged.pid",
             f"--seed-file={folder}/munge/munged.seed", f"--log-file={folder}/log/munged.log"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        _wait(lambda: os.path.exists(munge_socket), 20, "munged")
        procs.append(subprocess.Popen([shutil.which("slurmctld") or "/usr/sbin/slurmctld", "-D", "-i", "-f", conf],
                                      env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        procs.append(subprocess.Popen([shutil.which("slurmd") or "/usr/sbin/slurmd", "-D", "-N", "localhost", "-f", conf],
                                      env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))

        def node_idle():
            out = subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True, text=True)
            return out.returncode == 0 and out.stdout.strip() in ("idle", "mix", "alloc")

        _wait(node_idle, 60, "the node")
        yield env
    finally:
        # let finished jobs leave the queue, so their step daemons exit on their own
        with contextlib.suppress(Exception):
            _wait(lambda: not subprocess.run(["squeue", "-h"], env=env, capture_output=True, text=True).stdout.strip(),
                  30, "an empty queue")
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        _kill_steps(conf)


def _kill_steps(conf):
    """slurmstepd processes of this cluster (found by its SLURM_CONF) that outlived slurmd."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if not f.read().startswith(b"slurmstepd"):
                    continue
            with open(f"/proc/{pid}/environ", "rb") as f:
                if f"SLURM_CONF={conf}".encode() in f.read().split(b"\0"):
                    os.kill(int(pid), 9)
        except (OSError, ProcessLookupError):
            pass
