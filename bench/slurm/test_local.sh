#!/usr/bin/env bash
# A real single-node Slurm on this machine (Debian's slurm-wlm and munge, root): submit the
# sharded evaluation of three short pairs with tiny settings through submit.sh, wait for the
# merge job, and check that the merged table equals an unsharded run's row for row (wall
# times aside). Stops every daemon it started. Run by .ci/run after the test suite.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
srif="${SRIF_BIN:-$root/target/debug/srif}"
[ -x "$srif" ] || { echo "build srif first (cargo build)" >&2; exit 1; }
for tool in munged slurmctld slurmd sbatch squeue; do
    command -v "$tool" >/dev/null || { echo "missing $tool: apt-get install slurm-wlm munge" >&2; exit 1; }
done
work="$(mktemp -d /tmp/srif-slurm.XXXXXX)"
host="$(hostname -s)"
export SLURM_CONF="$work/slurm.conf"
cleanup() {
    [ -f "$work/slurmd.pid" ] && kill "$(cat "$work/slurmd.pid")" 2>/dev/null || true
    [ -f "$work/slurmctld.pid" ] && kill "$(cat "$work/slurmctld.pid")" 2>/dev/null || true
    [ -f "$work/munged.pid" ] && kill "$(cat "$work/munged.pid")" 2>/dev/null || true
    sleep 1
    rm -rf "$work"
}
trap cleanup EXIT
mkdir -p "$work/state" "$work/spool" "$work/munge" "$work/out"
# munge: a key of our own, its socket in the work folder.
dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 600 "$work/munge/munge.key"
munged --force --key-file="$work/munge/munge.key" --socket="$work/munge/socket" --pid-file="$work/munged.pid" --log-file="$work/munge/log" --seed-file="$work/munge/seed"
cat > "$SLURM_CONF" <<CONF
ClusterName=srif-ci
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$work/munge/socket
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
NodeName=$host CPUs=$(nproc) State=UNKNOWN
PartitionName=ci Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
for _ in $(seq 1 60); do
    sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|alloc)' && break
    sleep 1
done
sinfo -h -o '%P %T %c' || { echo "slurm did not come up" >&2; cat "$work"/*.log >&2; exit 1; }

gt="$root/tests/data/gt-dev"
pairs="$work/pairs.txt"
for t in t00 t01 t02; do echo "$gt/wuson_anim0_bind.obj $gt/wuson_anim0_$t.obj"; done > "$pairs"
flags=(--steps 8 --points 100 --hidden 16 --samples 20)
SRIF_BIN="$srif" SRIF_CPUS=1 "$root/bench/slurm/submit.sh" "$pairs" "$work/out/sharded" "${flags[@]}"
for _ in $(seq 1 300); do
    [ -z "$(squeue -h -o %i)" ] && break
    sleep 1
done
[ -z "$(squeue -h -o %i)" ] || { echo "jobs still queued after 5 minutes" >&2; squeue >&2; exit 1; }
[ -f "$work/out/sharded/results.csv" ] || { echo "the merge job wrote no table" >&2; cat "$work/out/sharded/logs/"* >&2; exit 1; }
tasks="$(ls "$work/out/sharded/logs" | grep -c '^task-')"
"$srif" eval "$pairs" --out "$work/out/whole" "${flags[@]}" >/dev/null 2>&1
strip() { cut -d, -f1,2,4- "$1"; }
if diff <(strip "$work/out/sharded/results.csv") <(strip "$work/out/whole/results.csv"); then
    echo "slurm: $tasks array tasks + merge; the merged table equals the unsharded run's"
else
    echo "slurm: the merged table differs from the unsharded run's" >&2
    exit 1
fi
