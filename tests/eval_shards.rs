//! Sharded `srif eval`: shards write one result per pair, the merge writes the same table as an
//! unsharded run (row for row, times aside), missing pairs are listed, finished pairs are not
//! run again, and results made with other settings are refused. (bench/slurm/test_local.sh
//! runs the same through a real single-node Slurm.)

use srif_studio::eval::shard::Shard;
use std::path::{Path, PathBuf};
use std::process::Command;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

fn pair_list(dir: &Path) -> PathBuf {
    let gt = data("gt-dev");
    let list = dir.join("pairs.txt");
    let lines: String = ["t00", "t01", "t02"]
        .iter()
        .map(|t| format!("{0}/wuson_anim0_bind.obj {0}/wuson_anim0_{t}.obj\n", gt.display()))
        .collect();
    std::fs::write(&list, lines).expect("pairs");
    list
}

fn eval(list: &Path, out: &Path, extra: &[&str]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("eval")
        .arg(list)
        .arg("--out")
        .arg(out)
        .args(["--steps", "8", "--points", "100", "--hidden", "16", "--samples", "20"])
        .args(extra)
        .output()
        .expect("srif runs");
    (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned() + &String::from_utf8_lossy(&o.stdout))
}

fn merge(out: &Path) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_srif")).args(["eval", "--merge"]).arg(out).output().expect("srif runs");
    (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned() + &String::from_utf8_lossy(&o.stdout))
}

/// results.csv without the wall-time column.
fn rows(out: &Path) -> Vec<String> {
    let csv = std::fs::read_to_string(out.join("results.csv")).expect("results.csv");
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').enumerate().filter(|(i, _)| *i != 2).map(|(_, v)| v).collect::<Vec<_>>().join(","))
        .collect()
}

#[test]
fn shard_arithmetic() {
    let env = |k: &str| match k {
        "SLURM_ARRAY_TASK_ID" => Some("3".to_string()),
        "SLURM_ARRAY_TASK_MIN" => Some("1".to_string()),
        "SLURM_ARRAY_TASK_COUNT" => Some("4".to_string()),
        _ => None,
    };
    assert_eq!(Shard::parse("slurm", &env).expect("slurm"), Shard { index: 3, count: 4 });
    assert_eq!(Shard::parse("2/5", &|_| None).expect("2/5"), Shard { index: 2, count: 5 });
    for bad in ["0/3", "4/3", "x/2", "3", "slurm"] {
        assert!(Shard::parse(bad, &|_| None).is_err(), "{bad}");
    }
    // Every pair in exactly one shard.
    for n in 1..6 {
        for i in 0..20 {
            assert_eq!((1..=n).filter(|&k| Shard { index: k, count: n }.owns(i)).count(), 1);
        }
    }
}

#[test]
fn shards_merge_into_the_unsharded_table() {
    let dir = tempfile::tempdir().expect("tempdir");
    let list = pair_list(dir.path());
    let whole = dir.path().join("whole");
    let (ok, log) = eval(&list, &whole, &[]);
    assert!(ok, "{log}");

    let sharded = dir.path().join("sharded");
    let (ok, log) = eval(&list, &sharded, &["--shard", "1/2"]);
    assert!(ok, "{log}");
    assert!(!sharded.join("results.csv").exists(), "a shard writes no table");
    // Half the shards: the merge writes what there is and lists the rest.
    let (ok, log) = merge(&sharded);
    assert!(ok, "{log}");
    assert!(log.contains("no result yet") && log.contains("wuson_anim0_bind__wuson_anim0_t01"), "{log}");
    assert!(std::fs::read_to_string(sharded.join("results.md")).expect("md").contains("no result yet"));
    let (ok, log) = eval(&list, &sharded, &["--shard", "2/2"]);
    assert!(ok, "{log}");
    let (ok, log) = merge(&sharded);
    assert!(ok, "{log}");
    assert_eq!(rows(&sharded), rows(&whole), "the merged table differs from the unsharded one");
    assert_eq!(std::fs::read_dir(sharded.join("pairs")).expect("pairs").count(), 3);

    // A requeued shard skips what it finished.
    let (ok, log) = eval(&list, &sharded, &["--shard", "1/2"]);
    assert!(ok && log.matches("done before, skipped").count() == 2, "{log}");
    // Other settings into the same folder are refused, not mixed in.
    let o = Command::new(env!("CARGO_BIN_EXE_srif"))
        .arg("eval")
        .arg(&list)
        .arg("--out")
        .arg(&sharded)
        .args(["--steps", "9", "--points", "100", "--hidden", "16", "--samples", "20", "--shard", "1/2"])
        .output()
        .expect("srif runs");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("other settings"), "{}", String::from_utf8_lossy(&o.stderr));
    // A failing pair is its result: the shard goes on.
    let broken = dir.path().join("broken.txt");
    std::fs::write(
        &broken,
        format!(
            "{0}/wuson_anim0_bind.obj {0}/no_such.obj\n{0}/wuson_anim0_bind.obj {0}/wuson_anim0_t00.obj\n",
            data("gt-dev").display()
        ),
    )
    .expect("list");
    let out = dir.path().join("broken");
    let (ok, log) = eval(&broken, &out, &[]);
    assert!(ok, "{log}");
    let md = std::fs::read_to_string(out.join("results.md")).expect("md");
    assert!(md.contains("no_such.obj"), "{md}");
}
