//! One job runner for all long work (loading, stages, saving, exports, file dialogs): each job
//! runs on a worker thread with a cancel flag and a progress value, and hands back a
//! *completion*, a closure that applies its result to the document. The UI drains finished
//! jobs once per frame, so no code outside the job knows what a job produces, and adding a
//! stage adds no arm to a central match.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};

/// A job's number, unique for the runner's lifetime.
pub(crate) type JobId = u64;

/// What a worker sees of its job: the cancel flag and where to report progress.
#[derive(Clone, Default)]
pub struct JobCtl {
    cancelled: Arc<AtomicBool>,
    /// Progress in millionths of the whole.
    progress: Arc<AtomicU32>,
}

impl JobCtl {
    pub(crate) fn cancel_flag(&self) -> &AtomicBool {
        &self.cancelled
    }
    pub fn is_cancelled(&self) -> bool {
        self.cancelled.load(Ordering::Relaxed)
    }
    pub fn cancel(&self) {
        self.cancelled.store(true, Ordering::Relaxed);
    }
    pub fn set_progress(&self, fraction: f32) {
        self.progress.store((fraction.clamp(0.0, 1.0) * 1e6) as u32, Ordering::Relaxed);
    }
    pub fn progress(&self) -> f32 {
        self.progress.load(Ordering::Relaxed) as f32 / 1e6
    }
}

/// How a job ended, as its completion sees it.
#[derive(Clone, Debug)]
pub struct JobEnd {
    pub id: JobId,
    pub label: String,
    /// The job was cancelled (its result may be partial or absent).
    pub cancelled: bool,
}

/// What a worker returns: applied to the document `T` on the UI thread.
pub(crate) type Completion<T> = Box<dyn FnOnce(&mut T, &JobEnd) + Send>;

/// A job's completion from a plain closure.
pub fn completion<T, F: FnOnce(&mut T, &JobEnd) + Send + 'static>(f: F) -> Completion<T> {
    Box::new(f)
}

/// A job in flight.
pub struct RunningJob {
    pub id: JobId,
    pub label: String,
    pub ctl: JobCtl,
}

/// Spawns jobs, tracks them, and hands back their completions.
pub struct JobRunner<T> {
    tx: Sender<(JobId, Completion<T>)>,
    rx: Receiver<(JobId, Completion<T>)>,
    running: Vec<RunningJob>,
    next_id: JobId,
    /// What a panicking job turns into (it cannot return its own completion).
    on_panic: fn(String) -> Completion<T>,
}

impl<T: 'static> JobRunner<T> {
    pub fn new(on_panic: fn(String) -> Completion<T>) -> Self {
        let (tx, rx) = channel();
        JobRunner { tx, rx, running: Vec::new(), next_id: 1, on_panic }
    }

    /// Run `work` on a worker thread. A panic inside becomes the `on_panic` completion, not a
    /// crash; a thread that cannot be started is an error.
    pub fn spawn<F>(&mut self, label: impl Into<String>, work: F) -> Result<JobId, String>
    where
        F: FnOnce(&JobCtl) -> Completion<T> + Send + 'static,
    {
        let id = self.next_id;
        self.next_id += 1;
        let ctl = JobCtl::default();
        let label = label.into();
        let tx = self.tx.clone();
        let on_panic = self.on_panic;
        let worker_ctl = ctl.clone();
        let job_label = label.clone();
        let spawned = std::thread::Builder::new().name(format!("job-{id}")).spawn(move || {
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(&worker_ctl)));
            let done = outcome.unwrap_or_else(|panic| {
                let text = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown".into());
                on_panic(format!("{job_label}: internal error: {text}"))
            });
            let _ = tx.send((id, done));
        });
        match spawned {
            Ok(_) => {
                self.running.push(RunningJob { id, label, ctl });
                Ok(id)
            }
            Err(e) => Err(format!("cannot start a worker thread: {e}")),
        }
    }

    /// Every job that finished since the last call, with its completion, in finishing order.
    pub(crate) fn drain(&mut self) -> Vec<(JobEnd, Completion<T>)> {
        let mut done = Vec::new();
        while let Ok((id, completion)) = self.rx.try_recv() {
            let Some(pos) = self.running.iter().position(|j| j.id == id) else { continue };
            let job = self.running.remove(pos);
            done.push((JobEnd { id, label: job.label, cancelled: job.ctl.is_cancelled() }, completion));
        }
        done
    }

    /// Drain and apply every finished job's completion to `target`.
    pub fn apply_finished(&mut self, target: &mut T) -> usize {
        let done = self.drain();
        let n = done.len();
        for (end, completion) in done {
            completion(target, &end);
        }
        n
    }

    pub fn cancel(&self, id: JobId) {
        if let Some(j) = self.running.iter().find(|j| j.id == id) {
            j.ctl.cancel();
        }
    }

    pub(crate) fn cancel_all(&self) {
        for j in &self.running {
            j.ctl.cancel();
        }
    }

    /// Progress of a running job (None once it has finished).
    pub fn progress(&self, id: JobId) -> Option<f32> {
        self.running.iter().find(|j| j.id == id).map(|j| j.ctl.progress())
    }

    pub fn running(&self) -> &[RunningJob] {
        &self.running
    }

    pub fn is_idle(&self) -> bool {
        self.running.is_empty()
    }
}
