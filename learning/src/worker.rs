//! A [`Learner`] on a thread of its own, so that the thread that acts never waits for updates.
//!
//! The acting thread queues jobs in order (store these transitions, learn for a step, end an
//! episode); whichever thread runs them, they run in that order on the one learner, so what it
//! computes does not depend on timing: a snapshot holds exactly the updates of the jobs queued
//! before it, as the inline learner would.
//!
//! The worker runs at the lowest priority (nice 19): on a machine with fewer cores than
//! processes the acting of every process comes first and the updates fill the time left,
//! instead of holding a core while the others wait for it. When the acting thread needs the
//! learner caught up (a snapshot at a weight-sync step, a hand-on, the checkpoint, or a full
//! queue), it does not wait for the nice-19 thread to get there: it runs the jobs still queued
//! itself, at its own priority, and the worker starts no job meanwhile. On a busy machine a
//! nice-19 thread gets about 1.5 % of a core against two nice-0 compilers; waiting for it held
//! every leg of the group, and the lockstep with them, for seconds (a priority inversion). What
//! the acting thread can still wait for is the one job the worker is running when it asks.

use crate::{Learner, LearnerError};
use shared::latency::{LatencyStats, LatencySummary};
use shared::messages::Transition;
use std::collections::VecDeque;
use std::path::Path;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

/// Jobs queued before the acting thread runs some itself (about 30 steps of six legs).
const QUEUE: usize = 256;

// Jobs live in the queue's preallocated ring: a boxed transition would allocate per job.
#[allow(clippy::large_enum_variant)]
enum Job {
    Store(Transition),
    Learn,
    EndEpisode(u64),
}

fn run(learner: &mut Learner, job: Job) -> Result<(), LearnerError> {
    match job {
        Job::Store(t) => learner.store_transition(&t),
        Job::Learn => learner.learn(),
        Job::EndEpisode(episode) => learner.end_episode(episode)?,
    }
    Ok(())
}

/// The worker's failure, or its end, as the acting thread sees it.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("learner thread: {0}")]
    Failed(String),
    #[error("learner thread ended")]
    Gone,
}

impl From<LearnerError> for WorkerError {
    fn from(e: LearnerError) -> Self {
        WorkerError::Failed(e.to_string())
    }
}

struct Queue {
    jobs: VecDeque<Job>,
    closed: bool,
    failed: Option<String>,
    /// The acting thread wants the learner: the worker starts no job until it is done (a
    /// mutex is not fair, and a worker that locks it again at once could keep it for many).
    wanted: bool,
}

/// Lock order: `learner` before `queue`. The queue's lock is held only to push or pop a job.
struct Shared {
    queue: Mutex<Queue>,
    /// Signalled when a job is queued or the queue is closed.
    ready: Condvar,
    learner: Mutex<Learner>,
}

impl Shared {
    fn queue(&self) -> Result<MutexGuard<'_, Queue>, WorkerError> {
        self.queue.lock().map_err(|_| WorkerError::Gone)
    }

    fn pop(&self) -> Result<Option<Job>, WorkerError> {
        Ok(self.queue()?.jobs.pop_front())
    }
}

pub struct LearnerThread {
    shared: Arc<Shared>,
    handle: Option<JoinHandle<()>>,
    /// How long the acting thread waited to have the learner caught up.
    waits: LatencyStats,
}

impl LearnerThread {
    /// Moves `learner` to a new worker thread. Called on the acting thread, which (like the
    /// worker) flushes subnormals to zero, so that the jobs it runs itself compute the same.
    pub fn spawn(learner: Learner) -> LearnerThread {
        crate::agent::flush_subnormals_to_zero();
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue {
                // A preallocated ring: queueing a job allocates nothing.
                jobs: VecDeque::with_capacity(QUEUE),
                closed: false,
                failed: None,
                wanted: false,
            }),
            ready: Condvar::new(),
            learner: Mutex::new(learner),
        });
        let worker = Arc::clone(&shared);
        let handle = std::thread::Builder::new()
            .name("learner".into())
            .spawn(move || {
                crate::agent::flush_subnormals_to_zero();
                // Lowest priority for this thread only (Linux: a thread id is a process id).
                // SAFETY: plain system calls on the calling thread.
                unsafe {
                    let tid = libc::gettid();
                    libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 19);
                }
                if let Err(e) = work(&worker)
                    && let Ok(mut q) = worker.queue.lock()
                {
                    q.failed = Some(match e {
                        WorkerError::Failed(message) => message,
                        gone => gone.to_string(),
                    });
                }
            })
            .expect("a thread can be spawned");
        LearnerThread {
            shared,
            handle: Some(handle),
            waits: LatencyStats::new(),
        }
    }

    fn send(&mut self, job: Job) -> Result<(), WorkerError> {
        let mut q = self.shared.queue()?;
        if let Some(e) = &q.failed {
            return Err(WorkerError::Failed(e.clone()));
        }
        if q.jobs.len() < QUEUE {
            q.jobs.push_back(job);
            drop(q);
            self.shared.ready.notify_one();
            return Ok(());
        }
        drop(q);
        // Full: the acting thread catches up itself rather than wait for the worker.
        self.caught_up(|learner| Ok(run(learner, job)?))
    }

    /// Runs `f` on the learner once every job queued so far has run: by this thread, at its
    /// priority, those the worker has not begun. The time until `f` starts is recorded as a
    /// wait.
    fn caught_up<R>(
        &mut self,
        f: impl FnOnce(&mut Learner) -> Result<R, WorkerError>,
    ) -> Result<R, WorkerError> {
        let start = Instant::now();
        let shared = Arc::clone(&self.shared);
        let waits = &mut self.waits;
        {
            let mut q = shared.queue()?;
            if let Some(e) = &q.failed {
                return Err(WorkerError::Failed(e.clone()));
            }
            q.wanted = true;
        }
        let result = (|| {
            let mut learner = shared.learner.lock().map_err(|_| WorkerError::Gone)?;
            while let Some(job) = shared.pop()? {
                run(&mut learner, job)?;
            }
            waits.record(start.elapsed().as_nanos() as u64);
            f(&mut learner)
        })();
        shared.queue()?.wanted = false;
        shared.ready.notify_one();
        result
    }

    pub fn store(&mut self, t: &Transition) -> Result<(), WorkerError> {
        self.send(Job::Store(*t))
    }

    pub fn learn(&mut self) -> Result<(), WorkerError> {
        self.send(Job::Learn)
    }

    pub fn end_episode(&mut self, episode: u64) -> Result<(), WorkerError> {
        self.send(Job::EndEpisode(episode))
    }

    pub fn hand_on(&mut self, dir: &Path) -> Result<(), WorkerError> {
        self.caught_up(|learner| Ok(learner.hand_on(dir)?))
    }

    /// A greedy evaluation's snapshot once every job before it has run.
    pub fn write_snapshot(&mut self, checkpoints: &Path) -> Result<(), WorkerError> {
        self.caught_up(|learner| Ok(learner.snapshot(checkpoints)?))
    }

    /// The actor's parameters after every job queued so far, into `out`; how many.
    pub fn snapshot(&mut self, out: &mut [f32]) -> Result<usize, WorkerError> {
        self.caught_up(|learner| {
            let mut n = 0;
            for (slot, v) in out.iter_mut().zip(learner.actor().parameters()) {
                *slot = v;
                n += 1;
            }
            Ok(n)
        })
    }

    /// Writes the checkpoint once every job before it has run.
    pub fn save(&mut self) -> Result<(), WorkerError> {
        self.caught_up(|learner| Ok(learner.save()?))
    }

    /// How long the acting thread waited for the learner to be caught up (snapshots at
    /// weight-sync steps, hand-ons, the checkpoint, a full queue).
    pub fn waits(&self) -> LatencySummary {
        self.waits.summary()
    }
}

impl Drop for LearnerThread {
    fn drop(&mut self) {
        // Closing the queue ends the worker after the jobs already queued.
        if let Ok(mut q) = self.shared.queue.lock() {
            q.closed = true;
        }
        self.shared.ready.notify_all();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The worker: runs queued jobs in order until the queue is closed and empty.
fn work(shared: &Shared) -> Result<(), WorkerError> {
    loop {
        {
            let mut q = shared.queue()?;
            while q.jobs.is_empty() || q.wanted {
                if q.closed && q.jobs.is_empty() {
                    return Ok(());
                }
                q = shared.ready.wait(q).map_err(|_| WorkerError::Gone)?;
            }
        }
        let mut learner = shared.learner.lock().map_err(|_| WorkerError::Gone)?;
        // The acting thread may have run it in the meantime.
        if let Some(job) = shared.pop()? {
            run(&mut learner, job)?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::RunConfig;
    use shared::run_config::PolicyKind;

    fn learner() -> Learner {
        let mut config = RunConfig::default();
        config.controller.ddpg.warmup_steps = 0;
        config.controller.ddpg.batch_size = 8;
        Learner::new(&config, PolicyKind::SingleLeg, 0, None, 0).unwrap()
    }

    fn transition(i: u32) -> Transition {
        let (obs, act) = shared::policy_io::Posing::plain(PolicyKind::SingleLeg).dims();
        let mut t = Transition {
            seq: u64::from(i),
            obs_dim: obs as u8,
            act_dim: act as u8,
            reward: (i % 7) as f32 * 0.1,
            ..Transition::default()
        };
        for k in 0..obs {
            t.obs[k] = ((i as usize * 7 + k) as f32).sin();
            t.next_obs[k] = ((i as usize * 7 + k + 1) as f32).sin();
        }
        for k in 0..act {
            t.action[k] = ((i as usize + k) as f32).cos();
        }
        t
    }

    /// Jobs run in order whoever runs them: a worker that was never given the time to run any
    /// (the acting thread caught up itself) gives the actor the inline learner gives.
    #[test]
    fn the_same_jobs_give_the_same_actor_inline_and_on_the_thread() {
        let mut inline = learner();
        let mut threaded = LearnerThread::spawn(learner());
        for i in 0..40 {
            let t = transition(i);
            inline.store_transition(&t);
            inline.learn();
            threaded.store(&t).unwrap();
            threaded.learn().unwrap();
        }
        let want: Vec<f32> = inline.actor().parameters().collect();
        let mut got = vec![0.0; want.len()];
        assert_eq!(threaded.snapshot(&mut got).unwrap(), want.len());
        assert_eq!(got, want);
        assert_eq!(threaded.waits().count, 1);
    }
}
