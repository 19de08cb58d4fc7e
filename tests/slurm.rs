//! The sharded evaluation through a real single-node Slurm (bench/slurm/test_local.sh): an
//! array of three tasks and the merge job, compared with an unsharded run. Needs root and
//! Debian's slurm-wlm and munge, which `.ci/run` installs; elsewhere it says why it did not run.

use std::process::Command;

fn have(tool: &str) -> bool {
    Command::new("sh").arg("-c").arg(format!("command -v {tool}")).output().is_ok_and(|o| o.status.success())
}

#[test]
fn a_slurm_job_array_and_its_merge_equal_an_unsharded_run() {
    let root = Command::new("id").arg("-u").output().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    let tools = ["munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo"].iter().all(|t| have(t));
    if !(root && tools) {
        eprintln!("skipped: needs root and slurm-wlm + munge (bash .ci/run installs them)");
        return;
    }
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/slurm/test_local.sh");
    let o = Command::new("bash").arg(&script).env("SRIF_BIN", env!("CARGO_BIN_EXE_srif")).output().expect("bash runs");
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "the Slurm run failed:\n{out}\n{err}");
    assert!(out.contains("the merged table equals the unsharded run's"), "{out}");
}
