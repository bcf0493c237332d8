//! Faulting in a buffer's fresh pages on a second thread while the first fills it.
//!
//! The first write to each page of a new allocation is a page fault; for the learner's training
//! rows at CORe50's size that is 60,000 faults, 0.1 s on one machine and 0.6 s in a VM that
//! backs a process's new memory only when it is first touched. [`filling`] has a helper thread
//! ask the kernel to map the pages the caller's closure is about to fill (Linux's
//! `MADV_POPULATE_WRITE`, from the far end back) while the closure writes from the front.
//! Populating never changes a byte, so the values are the closure's alone. Elsewhere, on
//! kernels before 5.14, or for fills under [`MIN_BYTES`], the closure runs alone.

/// A fill of fewer bytes than this is left to fault its pages in as it writes them.
pub const MIN_BYTES: usize = 16 << 20;

/// Run `fill` on `buf`, which it is to grow by `additional` elements, while (for at least
/// [`MIN_BYTES`] of them, within the spare capacity) a helper thread populates the pages those
/// elements will occupy, a few MB at a time from the far end, until it is done or `fill`
/// returns. Only those pages: capacity that `fill` will not use stays unmapped. If `fill`
/// reallocates `buf`, the helper populates or fails on what was freed, which is harmless.
pub fn filling<T, R>(
    buf: &mut Vec<T>,
    additional: usize,
    fill: impl FnOnce(&mut Vec<T>) -> R,
) -> R {
    let size = std::mem::size_of::<T>();
    let start = buf.as_ptr() as usize + buf.len() * size;
    let end = buf.as_ptr() as usize + buf.capacity().min(buf.len() + additional) * size;
    if end.saturating_sub(start) < MIN_BYTES || !imp::AVAILABLE {
        return fill(buf);
    }
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|s| {
        s.spawn(|| imp::populate_back_to_front(start, end, &stop));
        let out = fill(buf);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        out
    })
}

#[cfg(target_os = "linux")]
mod imp {
    use std::sync::atomic::{AtomicBool, Ordering};

    pub const AVAILABLE: bool = true;
    /// Populated per call, so that a stop is noticed soon.
    const CHUNK: usize = 4 << 20;

    /// `MADV_POPULATE_WRITE` on the whole pages of `start..end`, from the end, until `stop`.
    pub fn populate_back_to_front(start: usize, end: usize, stop: &AtomicBool) {
        // SAFETY: sysconf has no preconditions.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(4096) as usize;
        let (start, mut hi) = (start.div_ceil(page) * page, end / page * page);
        while hi > start && !stop.load(Ordering::Relaxed) {
            let lo = hi.saturating_sub(CHUNK).max(start);
            // SAFETY: populating only maps pages of a range the caller's buffer owns (or, if
            // it was reallocated, fails or maps freed pages); no byte is read or changed.
            let rc = unsafe {
                libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_POPULATE_WRITE)
            };
            if rc != 0 {
                // Before Linux 5.14 (EINVAL), or the buffer moved: leave the rest to the writes.
                return;
            }
            hi = lo;
        }
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    pub const AVAILABLE: bool = false;
    pub fn populate_back_to_front(_: usize, _: usize, _: &std::sync::atomic::AtomicBool) {}
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    /// Resident memory of this process, in bytes (`/proc/self/statm`).
    fn resident() -> usize {
        let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
        let pages: usize = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
        // SAFETY: sysconf has no preconditions.
        pages * unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as usize
    }

    #[test]
    fn the_helper_maps_pages_the_fill_never_touched_and_changes_no_value() {
        let n = (256 << 20) / 4;
        // Room for twice what it will hold: the second half must stay unmapped.
        let mut buf: Vec<u32> = Vec::with_capacity(2 * n);
        let before = resident();
        let mapped = filling(&mut buf, n, |buf| {
            // Write the first tenth only, wait (at most 20 s) for the rest to be mapped, and
            // give the helper 0.2 s more, in which it must map nothing beyond the 256 MB.
            buf.extend((0..n as u32 / 10).map(|i| i.wrapping_mul(2_654_435_761)));
            let t = std::time::Instant::now();
            while resident() < before + (250 << 20) && t.elapsed().as_secs() < 20 {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            std::thread::sleep(std::time::Duration::from_millis(200));
            resident() - before
        });
        assert!(
            (250 << 20..300 << 20).contains(&mapped),
            "{} MB of the 512 MB buffer mapped, for 256 MB of values",
            mapped >> 20
        );
        assert!(buf
            .iter()
            .enumerate()
            .all(|(i, &v)| v == (i as u32).wrapping_mul(2_654_435_761)));
    }
}
