//! Work handed to the rayon pool before its result is needed: chunks decompress while earlier
//! chunks are read, and observations are made while later messages are.
//!
//! A task sits in a shared slot that either a pool thread or the thread waiting for its result
//! takes, whichever comes first. This matters because the readers and the pipeline themselves
//! run on rayon workers (logs are ingested with `par_iter`): if every worker blocked on a task
//! still queued behind it, the pool would deadlock; instead the waiting thread runs the task
//! itself. With one worker that is every task, in order, as if there were no pool.

use std::any::Any;
use std::panic::{self, AssertUnwindSafe};
use std::sync::{mpsc, Arc, Mutex};

type Task<T> = Box<dyn FnOnce() -> T + Send>;

/// A task queued on the pool, and its result once there is one.
pub(crate) struct Background<T> {
    task: Arc<Mutex<Option<Task<T>>>>,
    receiver: mpsc::Receiver<Result<T, String>>,
    /// Boxed so that a pending task stays small inside the readers' queues.
    finished: Option<Box<Result<T, String>>>,
}

fn take<T>(slot: &Mutex<Option<Task<T>>>) -> Option<Task<T>> {
    // A panic elsewhere cannot leave the Option half-written, so a poisoned lock is still usable.
    slot.lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
        .take()
}

/// The message of a caught panic.
pub(crate) fn panic_message(panic: &(dyn Any + Send)) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

impl<T: Send + 'static> Background<T> {
    /// Queues `task` on the current rayon pool.
    pub fn spawn(task: impl FnOnce() -> T + Send + 'static) -> Background<T> {
        let (sender, receiver) = mpsc::sync_channel(1);
        let slot: Arc<Mutex<Option<Task<T>>>> = Arc::new(Mutex::new(Some(Box::new(task))));
        let worker_slot = Arc::clone(&slot);
        rayon::spawn(move || {
            if let Some(task) = take(&worker_slot) {
                // rayon aborts the process on a panic in a spawned task; the waiter reports it
                // instead, as it would had it run the task itself.
                let outcome = panic::catch_unwind(AssertUnwindSafe(task))
                    .map_err(|panic| panic_message(&*panic));
                // The waiter may have been dropped meanwhile; then nobody wants the result.
                let _ = sender.send(outcome);
            }
        });
        Background {
            task: slot,
            receiver,
            finished: None,
        }
    }

    /// Whether the result is there, so that [`Background::wait`] would not block.
    pub fn is_ready(&mut self) -> bool {
        if self.finished.is_none() {
            if let Ok(outcome) = self.receiver.try_recv() {
                self.finished = Some(Box::new(outcome));
            }
        }
        self.finished.is_some()
    }

    /// The result: runs the task here if no pool thread has started it, else waits for it.
    /// `Err` holds the message of a panic on the pool thread (a panic here propagates).
    pub fn wait(mut self) -> Result<T, String> {
        if let Some(outcome) = self.finished.take() {
            return *outcome;
        }
        if let Some(task) = take(&self.task) {
            return Ok(task());
        }
        self.receiver
            .recv()
            .unwrap_or_else(|_| Err("the task stopped without a result".to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::Background;

    #[test]
    fn one_worker_runs_the_tasks_it_waits_for_itself_in_order() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let results = pool.install(|| {
            let tasks: Vec<_> = (0..8).map(|i| Background::spawn(move || i * i)).collect();
            tasks
                .into_iter()
                .map(|t| t.wait().unwrap())
                .collect::<Vec<_>>()
        });
        assert_eq!(results, vec![0, 1, 4, 9, 16, 25, 36, 49]);
    }

    #[test]
    fn a_panic_on_a_pool_thread_is_an_error_for_the_waiter_not_an_abort() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let outcome = pool.install(|| {
            let mut task = Background::spawn(|| -> u32 { panic!("bad frame") });
            // Give a pool thread the chance to take it (the waiter would run it itself).
            let started = std::time::Instant::now();
            while !task.is_ready() && started.elapsed() < std::time::Duration::from_secs(10) {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            task.wait()
        });
        match outcome {
            Err(message) => assert!(message.contains("bad frame"), "{message}"),
            // The waiter ran it itself only if no pool thread started it within 10 s.
            Ok(_) => panic!("the panicking task returned a value"),
        }
    }
}
