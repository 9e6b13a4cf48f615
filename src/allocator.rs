//! The memory allocator: mimalloc, kept from handing memory back too soon.
//!
//! Every run allocates megabytes of planes and decoded images and frees them
//! at its end. The system allocator gives such blocks back to the kernel at
//! once, so the next run faults every page in again (and the kernel zeroes
//! it): decoding a 5-frame 1280×720 batch took 48 ms with 182 000 page
//! faults, 40 ms with 2 000 under mimalloc (`perf stat`, docs/performance.md). Set here, in
//! the library, so the binaries, benches and tests all measure the same thing.

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc.h (v3); libmimalloc-sys has no name for it.
const PURGE_DELAY_OPTION: libmimalloc_sys::mi_option_t = 15;

/// How long freed memory stays with the process before it goes back to the kernel.
/// mimalloc's 1 s is shorter than the gaps of a steady load, which then faulted memory
/// in again on every run (`seesay-load` at 4 clients: 8.1 batches/s, 11.3 without
/// purging); 10 s keeps it under load, and an idle service still shrinks (461 MiB to
/// 149 MiB 12 s after a load).
const PURGE_DELAY_MS: std::os::raw::c_long = 10_000;

/// Lengthens mimalloc's purge delay, unless `MIMALLOC_PURGE_DELAY` sets it. Call it
/// first thing in `main`.
pub fn tune() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a plain integer option; mimalloc reads it on each purge.
        unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY_OPTION, PURGE_DELAY_MS) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_purge_delay_option_is_the_one_tuned() {
        // The index is ours, not the crate's: if mimalloc renumbers its options, the
        // default read here stops being its documented 1000 ms.
        // SAFETY: reads a plain integer option.
        let default = unsafe { libmimalloc_sys::mi_option_get(PURGE_DELAY_OPTION) };
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            assert_eq!(default, 1000);
        }
        tune();
        // SAFETY: as above.
        let tuned = unsafe { libmimalloc_sys::mi_option_get(PURGE_DELAY_OPTION) };
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            assert_eq!(tuned, PURGE_DELAY_MS);
        }
    }
}
