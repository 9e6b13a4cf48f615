//! Admission against `--queue-capacity`: the runs accepted and not finished.
//!
//! A place in the queue is a [`Permit`]. Reserving one returns it; the run
//! holds it from the post until it has ended (queued, running, storing its
//! outcome), and dropping it gives the place back. No path releases a place
//! by hand, so none can forget to: a batch refused at decode, a client that
//! hangs up mid-upload, a run task that panics all drop their permit.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use super::budget::Lease;

/// The run queue was full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueueFull {
    pub capacity: usize,
}

/// Counts the places taken; shared by every [`Permit`].
#[derive(Debug)]
struct Places {
    capacity: usize,
    taken: AtomicUsize,
}

/// The admission count of one service.
#[derive(Debug, Clone)]
pub struct Admission {
    places: Arc<Places>,
}

/// One run's place in the queue, given back when dropped, with the bytes of the
/// memory budget the run holds (given back with it).
#[derive(Debug)]
#[must_use = "dropping a permit gives its place back at once"]
pub struct Permit {
    places: Arc<Places>,
    lease: Option<Lease>,
}

impl Admission {
    pub fn new(capacity: usize) -> Self {
        let admission = Self {
            places: Arc::new(Places {
                capacity: capacity.max(1),
                taken: AtomicUsize::new(0),
            }),
        };
        admission.update_gauge();
        admission
    }

    pub fn capacity(&self) -> usize {
        self.places.capacity
    }

    /// Runs accepted and not finished.
    pub fn in_flight(&self) -> usize {
        self.places.taken.load(Ordering::Acquire)
    }

    /// Whether a place is free now (taking none): a full queue refuses a post before its
    /// body is read.
    pub fn check_room(&self) -> Result<(), QueueFull> {
        let capacity = self.places.capacity;
        if self.in_flight() < capacity {
            Ok(())
        } else {
            Err(QueueFull { capacity })
        }
    }

    /// Takes a place for a run about to be stored, unless the queue is full.
    pub fn try_reserve(&self) -> Result<Permit, QueueFull> {
        let capacity = self.places.capacity;
        self.places
            .taken
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |taken| {
                (taken < capacity).then_some(taken + 1)
            })
            .map_err(|_| QueueFull { capacity })?;
        self.update_gauge();
        Ok(Permit {
            places: self.places.clone(),
            lease: None,
        })
    }

    /// Takes a place regardless of capacity: runs recovered at start were accepted before.
    pub fn reserve_recovered(&self) -> Permit {
        self.places.taken.fetch_add(1, Ordering::AcqRel);
        self.update_gauge();
        Permit {
            places: self.places.clone(),
            lease: None,
        }
    }

    fn update_gauge(&self) {
        metrics::gauge!("seesay_runs_in_flight").set(self.in_flight() as f64);
    }
}

impl Permit {
    /// Makes the run hold `lease` for as long as its place.
    pub fn hold(&mut self, lease: Lease) {
        self.lease = Some(lease);
    }
}

impl Drop for Permit {
    fn drop(&mut self) {
        let left = self.places.taken.fetch_sub(1, Ordering::AcqRel) - 1;
        metrics::gauge!("seesay_runs_in_flight").set(left as f64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reserving_beyond_capacity_is_refused_until_a_permit_is_dropped() {
        let admission = Admission::new(2);
        let first = admission.try_reserve().unwrap();
        let _second = admission.try_reserve().unwrap();
        assert_eq!(admission.try_reserve().unwrap_err(), QueueFull { capacity: 2 });
        assert_eq!(admission.check_room().unwrap_err(), QueueFull { capacity: 2 });
        drop(first);
        assert!(admission.check_room().is_ok());
        assert_eq!(admission.in_flight(), 1);
        assert!(admission.try_reserve().is_ok());
    }

    #[test]
    fn recovered_runs_take_places_beyond_capacity_and_give_them_back() {
        let admission = Admission::new(1);
        let recovered: Vec<Permit> = (0..3).map(|_| admission.reserve_recovered()).collect();
        assert_eq!(admission.in_flight(), 3);
        assert!(admission.try_reserve().is_err());
        drop(recovered);
        assert_eq!(admission.in_flight(), 0);
    }

    #[test]
    fn a_permit_moved_into_a_task_that_is_aborted_is_given_back() {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let admission = Admission::new(1);
        let permit = admission.try_reserve().unwrap();
        runtime.block_on(async {
            let task = tokio::spawn(async move {
                let _held = permit;
                std::future::pending::<()>().await;
            });
            tokio::task::yield_now().await;
            task.abort();
            let _ = task.await;
        });
        assert_eq!(admission.in_flight(), 0);
    }
}
