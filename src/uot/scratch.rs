//! The transport batch's two big buffers (costs, kernel), kept for the
//! next batch instead of handed back to the kernel.
//!
//! A batch of 5 × 1024² is two 20 MB buffers. The server tells glibc to
//! map every allocation over 1 MiB afresh and to give it back on free
//! (`tune_malloc`, for a flat memory floor), so each relocalization paid
//! for 40 MB of page faults and zeroing: `clear_page_erms` was 11 % of a
//! serving process's samples, and UOT took 43–50 ms in the server against
//! 30 ms in `bench relocalize`, where glibc's own threshold had risen and
//! reused the heap. Huge pages ([`zeroed`]) cut the faults, not the
//! zeroing. So up to [`KEEP_BYTES`] of them are kept: enough for the
//! batches of one or two requests, which are most of them; a larger batch
//! allocates, and what it frees beyond the cap goes back.
//!
//! A reused buffer holds whatever its last batch left: callers write
//! every element before reading one (the cost pass and the kernel's
//! first pass both do).

use std::sync::Mutex;

/// Retained bytes, at most.
pub const KEEP_BYTES: usize = 96 << 20;

static POOL: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());

/// A buffer of `len` floats whose contents are unspecified (stale values
/// of an earlier batch, or zeros): the smallest kept one that fits, or a
/// fresh one.
pub fn take(len: usize) -> Vec<f32> {
    let kept = {
        let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
        let fit = (0..pool.len())
            .filter(|&k| pool[k].capacity() >= len)
            .min_by_key(|&k| pool[k].capacity());
        fit.map(|k| pool.swap_remove(k))
    };
    match kept {
        Some(mut v) => {
            // within capacity: no reallocation, and no writes but the growth's
            v.resize(len, 0.0);
            v
        }
        None => zeroed(len),
    }
}

/// Returns a buffer for a later [`take`], if the pool has room for it
/// (the smallest kept ones make way for a larger one).
pub fn give(v: Vec<f32>) {
    let bytes = |v: &Vec<f32>| v.capacity() * std::mem::size_of::<f32>();
    if bytes(&v) > KEEP_BYTES || v.capacity() == 0 {
        return;
    }
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    pool.push(v);
    pool.sort_by_key(|v| std::cmp::Reverse(v.capacity()));
    while pool.iter().map(bytes).sum::<usize>() > KEEP_BYTES {
        pool.pop();
    }
}

/// `len` zeros, in memory asked to be backed by huge pages where it is
/// large enough to be worth it.
///
/// In 4 KiB pages the first-touch faults were 6.6 % of `bench
/// relocalize`'s samples and half the cost matrix's time (12–24 ms for 5 ×
/// 1024², 20 MB, against 4–5 ms in 2 MiB pages touched by the threads
/// that fill them). These machines run transparent huge pages in
/// `madvise` mode, so they must be asked for, and before the first touch:
/// a zeroed allocation this size is fresh mapped memory, untouched until
/// written.
pub fn zeroed(len: usize) -> Vec<f32> {
    let v = vec![0.0f32; len];
    let bytes = len * std::mem::size_of::<f32>();
    #[cfg(target_os = "linux")]
    if bytes >= 4 << 20 {
        const PAGE: usize = 4096;
        let start = (v.as_ptr() as usize).div_ceil(PAGE) * PAGE;
        let end = (v.as_ptr() as usize + bytes) / PAGE * PAGE;
        if end > start {
            // SAFETY: the range lies within the vector's allocation; the
            // advice changes how it is backed, not its contents (a hint the
            // kernel may ignore, so its result is not checked)
            unsafe {
                libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
            }
        }
    }
    v
}

#[cfg(test)]
mod tests {
    #[test]
    fn buffers_come_back_at_the_asked_length_and_the_pool_stays_bounded() {
        let a = super::take(1000);
        assert_eq!(a.len(), 1000);
        super::give(a);
        let b = super::take(600);
        assert_eq!(b.len(), 600);
        assert!(b.capacity() >= 600);
        super::give(b);
        super::give(Vec::with_capacity(super::KEEP_BYTES)); // too big: dropped
        let kept: usize = super::POOL
            .lock()
            .unwrap()
            .iter()
            .map(|v| v.capacity() * 4)
            .sum();
        assert!(kept <= super::KEEP_BYTES, "{kept}");
    }
}
