//! A [`Learner`] on a thread of its own, so that the thread that acts never waits for updates.
//!
//! The acting thread sends jobs in order (store these transitions, learn for a step, end an
//! episode, take a snapshot of the actor); the worker runs them in that order, so what it
//! computes does not depend on timing: a snapshot holds exactly the updates of the jobs sent
//! before it, as the inline learner would. The worker runs at the lowest priority (nice 19):
//! on a machine with fewer cores than processes the acting of every process comes first and
//! the updates fill the time left, instead of holding a core while the others wait for it.
//! A snapshot (at a weight-sync step) and the end of the run wait for the worker to catch up.

use crate::{Learner, LearnerError};
use shared::messages::Transition;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// Jobs in flight before the acting thread waits for the worker (about 30 steps of six legs).
const QUEUE: usize = 256;

// Jobs live in the channel's preallocated ring: a boxed transition would allocate per job.
#[allow(clippy::large_enum_variant)]
enum Job {
    Store(Transition),
    Learn,
    EndEpisode(u64),
    HandOn(PathBuf),
    Snapshot,
    Save,
}

enum Reply {
    /// A snapshot is in the shared buffer, or a save is done.
    Done,
    Failed(String),
}

/// The worker's failure, or its end, as the acting thread sees it.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("learner thread: {0}")]
    Failed(String),
    #[error("learner thread ended")]
    Gone,
}

pub struct LearnerThread {
    jobs: SyncSender<Job>,
    replies: Receiver<Reply>,
    snapshot: Arc<Mutex<Vec<f32>>>,
    handle: Option<JoinHandle<()>>,
}

impl LearnerThread {
    pub fn spawn(learner: Learner) -> LearnerThread {
        // A bounded channel is a preallocated ring: sending a job allocates nothing.
        let (jobs, job_rx) = sync_channel::<Job>(QUEUE);
        let (reply_tx, replies) = sync_channel::<Reply>(4);
        let snapshot = Arc::new(Mutex::new(Vec::with_capacity(shared::messages::MAX_PARAMS)));
        let shared_snapshot = Arc::clone(&snapshot);
        let handle = std::thread::Builder::new()
            .name("learner".into())
            .spawn(move || {
                crate::ddpg::flush_subnormals_to_zero();
                // Lowest priority for this thread only (Linux: a thread id is a process id).
                // SAFETY: plain system calls on the calling thread.
                unsafe {
                    let tid = libc::gettid();
                    libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 19);
                }
                work(learner, job_rx, reply_tx, shared_snapshot);
            })
            .expect("a thread can be spawned");
        LearnerThread {
            jobs,
            replies,
            snapshot,
            handle: Some(handle),
        }
    }

    fn send(&self, job: Job) -> Result<(), WorkerError> {
        self.check()?;
        self.jobs.send(job).map_err(|_| self.failure())
    }

    /// A failure the worker reported, without waiting.
    fn check(&self) -> Result<(), WorkerError> {
        match self.replies.try_recv() {
            Ok(Reply::Failed(e)) => Err(WorkerError::Failed(e)),
            _ => Ok(()),
        }
    }

    fn failure(&self) -> WorkerError {
        match self.replies.recv() {
            Ok(Reply::Failed(e)) => WorkerError::Failed(e),
            _ => WorkerError::Gone,
        }
    }

    fn wait(&self) -> Result<(), WorkerError> {
        match self.replies.recv() {
            Ok(Reply::Done) => Ok(()),
            Ok(Reply::Failed(e)) => Err(WorkerError::Failed(e)),
            Err(_) => Err(WorkerError::Gone),
        }
    }

    pub fn store(&self, t: &Transition) -> Result<(), WorkerError> {
        self.send(Job::Store(*t))
    }

    pub fn learn(&self) -> Result<(), WorkerError> {
        self.send(Job::Learn)
    }

    pub fn end_episode(&self, episode: u64) -> Result<(), WorkerError> {
        self.send(Job::EndEpisode(episode))
    }

    pub fn hand_on(&self, dir: PathBuf) -> Result<(), WorkerError> {
        self.send(Job::HandOn(dir))?;
        self.wait()
    }

    /// The actor's parameters after every job sent so far, into `out`.
    pub fn snapshot(&self, out: &mut [f32]) -> Result<usize, WorkerError> {
        self.send(Job::Snapshot)?;
        self.wait()?;
        let params = self.snapshot.lock().map_err(|_| WorkerError::Gone)?;
        let n = params.len().min(out.len());
        out[..n].copy_from_slice(&params[..n]);
        Ok(n)
    }

    /// Writes the checkpoint once every job before it has run.
    pub fn save(&self) -> Result<(), WorkerError> {
        self.send(Job::Save)?;
        self.wait()
    }
}

impl Drop for LearnerThread {
    fn drop(&mut self) {
        // Closing the queue ends the worker after the jobs already sent.
        let (closed, _) = sync_channel(0);
        drop(std::mem::replace(&mut self.jobs, closed));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn work(
    mut learner: Learner,
    jobs: Receiver<Job>,
    replies: SyncSender<Reply>,
    snapshot: Arc<Mutex<Vec<f32>>>,
) {
    let fail = |e: LearnerError| {
        let _ = replies.send(Reply::Failed(e.to_string()));
    };
    while let Ok(job) = jobs.recv() {
        match job {
            Job::Store(t) => learner.store_transition(&t),
            Job::Learn => learner.learn(),
            Job::EndEpisode(episode) => {
                if let Err(e) = learner.end_episode(episode) {
                    return fail(e);
                }
            }
            Job::HandOn(dir) => match learner.hand_on(&dir) {
                Ok(()) => {
                    let _ = replies.send(Reply::Done);
                }
                Err(e) => return fail(e),
            },
            Job::Snapshot => {
                if let Ok(mut out) = snapshot.lock() {
                    out.clear();
                    out.extend(learner.actor().parameters());
                }
                let _ = replies.send(Reply::Done);
            }
            Job::Save => match learner.save() {
                Ok(()) => {
                    let _ = replies.send(Reply::Done);
                }
                Err(e) => return fail(e),
            },
        }
    }
}
