//! The memory budget (`--memory-budget`): bytes, as admission counts runs.
//!
//! A post takes a [`Lease`] on the bytes of its body before the body is read,
//! grows it by what decoding and running its batch will hold (costed from the
//! images' headers, before any pixel is decoded), and shrinks it to the run's
//! share once the body is stored; the run holds it until it has ended, and
//! dropping it gives the bytes back. A request that could never fit is told
//! so (`413`), one that does not fit now is told to retry (`429`).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Why a lease was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OverBudget {
    /// More than the whole budget: no wait helps.
    NeverFits { need: u64, total: u64 },
    /// More than is free now, while other runs hold the rest.
    NotNow { need: u64, free: u64, total: u64 },
}

#[derive(Debug)]
struct Bytes {
    total: u64,
    used: AtomicU64,
}

/// The memory budget of one service.
#[derive(Debug, Clone)]
pub struct MemoryBudget {
    bytes: Arc<Bytes>,
}

/// Bytes of the budget held by one request or run, given back when dropped.
#[derive(Debug)]
#[must_use = "dropping a lease gives its bytes back at once"]
pub struct Lease {
    bytes: Arc<Bytes>,
    held: u64,
}

impl MemoryBudget {
    pub fn new(total: u64) -> Self {
        let budget = Self {
            bytes: Arc::new(Bytes {
                total: total.max(1),
                used: AtomicU64::new(0),
            }),
        };
        metrics::gauge!("seesay_memory_budget_bytes").set(budget.total() as f64);
        budget.update_gauge();
        budget
    }

    pub fn total(&self) -> u64 {
        self.bytes.total
    }

    /// Bytes held by leases now.
    pub fn used(&self) -> u64 {
        self.bytes.used.load(Ordering::Acquire)
    }

    /// A lease of `need` bytes, unless they do not fit.
    pub fn try_lease(&self, need: u64) -> Result<Lease, OverBudget> {
        let mut lease = Lease {
            bytes: self.bytes.clone(),
            held: 0,
        };
        lease.try_grow(need)?;
        Ok(lease)
    }

    /// A lease of `bytes` that is taken even when they do not fit, for memory that is
    /// held already (an event made): the budget then reads fuller, and new requests wait.
    pub fn lease_anyway(&self, bytes: u64) -> Lease {
        self.bytes.used.fetch_add(bytes, Ordering::AcqRel);
        self.update_gauge();
        Lease {
            bytes: self.bytes.clone(),
            held: bytes,
        }
    }

    fn update_gauge(&self) {
        metrics::gauge!("seesay_memory_leased_bytes").set(self.used() as f64);
    }
}

impl Lease {
    /// The bytes this lease holds.
    pub fn held(&self) -> u64 {
        self.held
    }

    /// Holds `extra` bytes more, unless they do not fit (then it holds what it held).
    pub fn try_grow(&mut self, extra: u64) -> Result<(), OverBudget> {
        let total = self.bytes.total;
        if self.held.saturating_add(extra) > total {
            return Err(OverBudget::NeverFits {
                need: self.held.saturating_add(extra),
                total,
            });
        }
        self.bytes
            .used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |used| {
                let after = used.checked_add(extra)?;
                (after <= total).then_some(after)
            })
            .map_err(|used| OverBudget::NotNow {
                need: extra,
                free: total.saturating_sub(used),
                total,
            })?;
        self.held += extra;
        self.update_gauge();
        Ok(())
    }

    /// Gives back all but `bytes` (nothing when it holds no more).
    pub fn shrink_to(&mut self, bytes: u64) {
        let freed = self.held.saturating_sub(bytes);
        self.bytes.used.fetch_sub(freed, Ordering::AcqRel);
        self.held -= freed;
        self.update_gauge();
    }

    fn update_gauge(&self) {
        metrics::gauge!("seesay_memory_leased_bytes").set(self.bytes.used.load(Ordering::Acquire) as f64);
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        self.shrink_to(0);
    }
}

/// The default budget: a quarter of the memory this process may use (its cgroup's
/// limit when it has one, else the machine's), at least 256 MiB; `None` when neither
/// can be read.
pub fn default_total() -> Option<u64> {
    let machine = std::fs::read_to_string("/proc/meminfo").ok().and_then(|text| {
        text.lines()
            .find_map(|l| l.strip_prefix("MemTotal:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            .map(|kib| kib * 1024)
    });
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok());
    let limit = match (machine, cgroup) {
        (Some(m), Some(c)) => m.min(c),
        (m, c) => m.or(c)?,
    };
    Some((limit / 4).max(MIN_DEFAULT_BYTES))
}

/// The smallest default budget.
pub const MIN_DEFAULT_BYTES: u64 = 256 << 20;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leases_take_bytes_and_give_them_back_when_dropped() {
        let budget = MemoryBudget::new(100);
        let a = budget.try_lease(60).unwrap();
        assert_eq!(budget.used(), 60);
        assert_eq!(
            budget.try_lease(50).unwrap_err(),
            OverBudget::NotNow {
                need: 50,
                free: 40,
                total: 100
            }
        );
        drop(a);
        assert_eq!(budget.used(), 0);
        assert!(budget.try_lease(100).is_ok());
        assert_eq!(budget.used(), 0, "the lease above was dropped at once");
    }

    #[test]
    fn a_lease_taken_anyway_may_pass_the_total_and_makes_others_wait() {
        let budget = MemoryBudget::new(100);
        let events = budget.lease_anyway(150);
        assert_eq!(budget.used(), 150);
        assert!(matches!(budget.try_lease(1), Err(OverBudget::NotNow { free: 0, .. })));
        drop(events);
        assert_eq!(budget.used(), 0);
        assert!(budget.try_lease(100).is_ok());
    }

    #[test]
    fn more_than_the_whole_budget_never_fits() {
        let budget = MemoryBudget::new(100);
        assert_eq!(
            budget.try_lease(101).unwrap_err(),
            OverBudget::NeverFits { need: 101, total: 100 }
        );
        let mut lease = budget.try_lease(70).unwrap();
        assert_eq!(
            lease.try_grow(31).unwrap_err(),
            OverBudget::NeverFits { need: 101, total: 100 }
        );
        assert_eq!(lease.held(), 70, "a refused growth keeps what was held");
        assert_eq!(budget.used(), 70);
    }

    #[test]
    fn a_lease_grows_and_shrinks_within_the_budget() {
        let budget = MemoryBudget::new(100);
        let mut lease = budget.try_lease(10).unwrap();
        lease.try_grow(50).unwrap();
        assert_eq!((lease.held(), budget.used()), (60, 60));
        let other = budget.try_lease(40).unwrap();
        assert!(matches!(lease.try_grow(1), Err(OverBudget::NotNow { free: 0, .. })));
        lease.shrink_to(20);
        assert_eq!((lease.held(), budget.used()), (20, 60));
        lease.shrink_to(500);
        assert_eq!(lease.held(), 20, "shrinking never grows");
        drop(other);
        drop(lease);
        assert_eq!(budget.used(), 0);
    }

    #[test]
    fn the_default_is_a_quarter_of_the_memory_and_at_least_256_mib() {
        let total = default_total().expect("/proc/meminfo is readable here");
        assert!(total >= MIN_DEFAULT_BYTES);
    }
}
