//! `kill -9` during a session save, at random moments, leaves a complete session: the previous
//! one or the new one, never a mix of their files, and the user's own file in the folder
//! survives. A child process (this test binary, re-run in saver mode) saves generation after
//! generation; the parent kills it and reads the folder back each time.

use srif_studio::app::StudioState;
use srif_studio::app::session::{SessionSaver, read_session, save_session};
use std::path::Path;
use std::process::Command;

const CHILD_DIR: &str = "SRIF_SESSION_SAVER_DIR";

/// Stage files that all carry the generation, one big enough to make the save take a while.
fn savers(generation: u64) -> Vec<SessionSaver> {
    let first: SessionSaver = Box::new(move |ctx| {
        std::fs::write(ctx.dir.join("a.txt"), format!("generation {generation}")).map_err(|e| e.to_string())?;
        std::fs::create_dir_all(ctx.dir.join("stage")).map_err(|e| e.to_string())?;
        std::fs::write(ctx.dir.join("stage/b.bin"), vec![(generation % 251) as u8; 4 << 20])
            .map_err(|e| e.to_string())?;
        Ok(Some(("gen", serde_json::json!(generation))))
    });
    let second: SessionSaver = Box::new(move |ctx| {
        std::fs::write(ctx.dir.join("c.txt"), format!("generation {generation}")).map_err(|e| e.to_string())?;
        Ok(Some(("also", serde_json::json!({ "gen": generation, "file": "c.txt" }))))
    });
    vec![first, second]
}

/// The generation a complete session folder holds; panics on any mix.
fn check(dir: &Path) -> u64 {
    let session = read_session(dir).unwrap_or_else(|e| panic!("the session does not read back: {e}"));
    let generation = session.value["gen"].as_u64().expect("a generation");
    assert_eq!(session.value["also"]["gen"].as_u64(), Some(generation));
    for f in ["a.txt", "c.txt"] {
        assert_eq!(
            std::fs::read_to_string(dir.join(f)).expect(f),
            format!("generation {generation}"),
            "{f} is from another save"
        );
    }
    let big = std::fs::read(dir.join("stage/b.bin")).expect("b.bin");
    assert!(
        big.len() == 4 << 20 && big.iter().all(|&b| b == (generation % 251) as u8),
        "stage/b.bin is from another save or cut short"
    );
    assert_eq!(std::fs::read_to_string(dir.join("notes.txt")).expect("the user's file is kept"), "mine");
    generation
}

#[test]
#[ignore = "the child half of kill_9_during_a_session_save_leaves_a_complete_session"]
fn child_saves_sessions_until_killed() {
    let Ok(dir) = std::env::var(CHILD_DIR) else { return };
    let dir = Path::new(&dir);
    let mut generation = read_session(dir).ok().and_then(|s| s.value["gen"].as_u64()).unwrap_or(0);
    loop {
        generation += 1;
        save_session(dir, &StudioState::default(), savers(generation)).expect("save");
    }
}

#[test]
fn kill_9_during_a_session_save_leaves_a_complete_session() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("session");
    save_session(&dir, &StudioState::default(), savers(0)).expect("first save");
    std::fs::write(dir.join("notes.txt"), "mine").expect("the user's file");
    assert_eq!(check(&dir), 0);
    let mut seed = 0x9e3779b97f4a7c15u64;
    let mut seen = Vec::new();
    for round in 0..10 {
        let mut child = Command::new(std::env::current_exe().expect("this test binary"))
            .args(["--exact", "child_saves_sessions_until_killed", "--ignored", "--nocapture", "--test-threads", "1"])
            .env(CHILD_DIR, &dir)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn the saver");
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        std::thread::sleep(std::time::Duration::from_millis(30 + seed % 400));
        child.kill().expect("kill -9");
        child.wait().expect("wait");
        let generation = check(&dir);
        println!("round {round}: killed; the folder holds generation {generation}");
        seen.push(generation);
    }
    // The saver got somewhere (so the kills landed in saves, not before the first one).
    assert!(seen.last().copied().unwrap_or(0) > 0, "no save ever finished: {seen:?}");
    // And a plain save afterwards cleans up whatever the last kill left beside the folder.
    let last = check(&dir);
    save_session(&dir, &StudioState::default(), savers(last + 1)).expect("save after the kills");
    assert_eq!(check(&dir), last + 1);
    let leftovers: Vec<String> = std::fs::read_dir(tmp.path())
        .expect("list")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != "session")
        .collect();
    assert!(leftovers.is_empty(), "left beside the session: {leftovers:?}");
}

#[test]
fn saving_into_a_folder_of_other_files_is_refused_and_touches_nothing() {
    let tmp = tempfile::tempdir().expect("tempdir");
    std::fs::write(tmp.path().join("mesh.obj"), "v 0 0 0").expect("write");
    let err = save_session(tmp.path(), &StudioState::default(), savers(1)).expect_err("refused");
    assert!(err.contains("other files"), "{err}");
    let names: Vec<String> = std::fs::read_dir(tmp.path())
        .expect("list")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["mesh.obj"]);
}
