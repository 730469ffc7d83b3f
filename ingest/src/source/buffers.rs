//! The large byte buffers that chunks are copied and decompressed into, recycled instead of
//! freed.
//!
//! A chunk's bytes live as long as any message sliced from it (a camera frame can keep one
//! alive until its window is cut), then go back to the allocator. For buffers of a few MB,
//! glibc gives that memory back to the kernel (`munmap`, or a trim of the arena's top), so the
//! next chunk's buffer is fresh memory that page-faults in, 4 KB at a time, as zstd writes it:
//! 14 % of a message-heavy ingest at `--jobs 1`. Here the last [`Bytes`] of a chunk puts its
//! buffer back into a small pool, and the next chunk of about that size takes it, warm.

use std::sync::Mutex;

use bytes::Bytes;

/// Buffers kept for reuse at most: the chunks in flight (the read-ahead and the camera frames
/// that still hold theirs) are about this many per thread, and more would only hold memory.
const MAX_POOLED: usize = 16;
/// Bytes kept in all, so that a log of large chunks leaves at most this much resident.
const MAX_POOLED_BYTES: usize = 128 << 20;
/// Smaller buffers come from the allocator, which recycles those well; they would also take a
/// pooled chunk's buffer from the next chunk.
const MIN_POOLED_CAPACITY: usize = 64 << 10;
/// Largest buffer kept: bigger chunks are rare, and a pooled 100 MB buffer would be resident
/// long after the chunk that needed it.
const MAX_POOLED_CAPACITY: usize = 64 << 20;

/// `capacity` rounded up to a multiple of an eighth of the next power of two (1.05 and 1.08 MB
/// both to 1.25 MB). Chunks that a writer closes at "1 MiB or more" differ by a few KB; buffers of
/// exactly their sizes would fit the next chunk only half the time.
fn size_class(capacity: usize) -> usize {
    if capacity <= MIN_POOLED_CAPACITY {
        return capacity;
    }
    let step = capacity.next_power_of_two() / 8;
    capacity.div_ceil(step).saturating_mul(step)
}

/// A pool of buffers; the readers share [`CHUNKS`].
pub(crate) struct BufferPool {
    free: Mutex<Vec<Vec<u8>>>,
}

/// The pool the chunk readers take from.
pub(crate) static CHUNKS: BufferPool = BufferPool::new();

impl BufferPool {
    pub(crate) const fn new() -> BufferPool {
        BufferPool {
            free: Mutex::new(Vec::new()),
        }
    }

    fn free(&self) -> std::sync::MutexGuard<'_, Vec<Vec<u8>>> {
        // The pool holds plain Vecs: a panic while it was locked cannot leave it inconsistent.
        self.free
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// An empty buffer with room for at least `capacity` bytes: the smallest pooled buffer
    /// that fits, else a new one.
    pub(crate) fn take(&self, capacity: usize) -> Vec<u8> {
        if capacity < MIN_POOLED_CAPACITY {
            return Vec::with_capacity(capacity);
        }
        let reused = {
            let mut free = self.free();
            let best = free
                .iter()
                .enumerate()
                .filter(|(_, buffer)| buffer.capacity() >= capacity)
                .min_by_key(|(_, buffer)| buffer.capacity())
                .map(|(index, _)| index);
            best.map(|index| free.swap_remove(index))
        };
        match reused {
            Some(mut buffer) => {
                buffer.clear();
                buffer
            }
            None => Vec::with_capacity(size_class(capacity)),
        }
    }

    /// A shared copy of `data`.
    pub(crate) fn copy_of(&'static self, data: &[u8]) -> Bytes {
        let mut buffer = self.take(data.len());
        buffer.extend_from_slice(data);
        self.shared(buffer)
    }

    /// Shares `buffer` as [`Bytes`]; once the last slice of it is dropped, it returns here.
    pub(crate) fn shared(&'static self, buffer: Vec<u8>) -> Bytes {
        if buffer.capacity() < MIN_POOLED_CAPACITY {
            return Bytes::from(buffer);
        }
        Bytes::from_owner(Pooled { buffer, pool: self })
    }

    /// Frees the idle buffers, so that a long-running process (`--watch`, `mcrl serve`) does
    /// not keep them between batches. Buffers still in use come back as before.
    pub(crate) fn release_idle(&self) {
        self.free().clear();
    }

    fn give_back(&self, buffer: Vec<u8>) {
        if !(MIN_POOLED_CAPACITY..=MAX_POOLED_CAPACITY).contains(&buffer.capacity()) {
            return;
        }
        let mut free = self.free();
        let pooled: usize = free.iter().map(Vec::capacity).sum();
        if free.len() < MAX_POOLED && pooled + buffer.capacity() <= MAX_POOLED_BYTES {
            free.push(buffer);
        } else if let Some(smallest) = free
            .iter_mut()
            .filter(|kept| kept.capacity() < buffer.capacity())
            .min_by_key(|kept| kept.capacity())
        {
            // A full pool keeps the larger buffers: a small one is cheap to allocate again.
            if pooled - smallest.capacity() + buffer.capacity() <= MAX_POOLED_BYTES {
                *smallest = buffer;
            }
        }
    }
}

/// The owner of a shared buffer: gives it back to its pool when dropped.
struct Pooled {
    buffer: Vec<u8>,
    pool: &'static BufferPool,
}

impl AsRef<[u8]> for Pooled {
    fn as_ref(&self) -> &[u8] {
        &self.buffer
    }
}

impl Drop for Pooled {
    fn drop(&mut self) {
        self.pool.give_back(std::mem::take(&mut self.buffer));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fresh_pool() -> &'static BufferPool {
        Box::leak(Box::new(BufferPool::new()))
    }

    #[test]
    fn the_last_slice_dropped_gives_the_buffer_back_and_the_next_take_reuses_it() {
        let pool = fresh_pool();
        let mut buffer = pool.take(3 << 20);
        buffer.extend((0..3 << 20).map(|i: usize| i as u8));
        let address = buffer.as_ptr();
        let bytes = pool.shared(buffer);
        let slice = bytes.slice(1000..1010);
        drop(bytes);
        assert!(pool.free().is_empty(), "a slice still holds the buffer");
        let expected: Vec<u8> = (1000..1010).map(|i: usize| i as u8).collect();
        assert_eq!(&slice[..], &expected[..]);
        drop(slice);
        assert_eq!(pool.free().len(), 1);
        let again = pool.take(1 << 20);
        assert_eq!(again.as_ptr(), address);
        assert!(again.is_empty());
        assert!(pool.free().is_empty());
        // Too small a buffer is not handed out: a new one is made.
        drop(pool.shared(again));
        let bigger = pool.take(4 << 20);
        assert_ne!(bigger.as_ptr(), address);
        assert!(bigger.capacity() >= 4 << 20);
        assert_eq!(&pool.copy_of(b"chunk")[..], b"chunk");
    }

    #[test]
    fn sizes_round_up_to_one_of_eight_steps_per_power_of_two() {
        assert_eq!(size_class(1_048_581), 1_310_720);
        assert_eq!(size_class(1_085_502), 1_310_720);
        assert_eq!(size_class(1 << 20), 1 << 20);
        assert_eq!(size_class(100), 100);
        for capacity in [65_537, 1_000_000, 3_333_333, 60 << 20] {
            let class = size_class(capacity);
            assert!(
                class >= capacity && class <= capacity + capacity / 4,
                "{capacity}"
            );
        }
    }

    #[test]
    fn the_pool_keeps_the_smallest_fit_and_drops_what_it_should_not_hold() {
        let pool = fresh_pool();
        for capacity in [8 << 20, 2 << 20, 4 << 20] {
            drop(pool.shared(Vec::with_capacity(capacity)));
        }
        assert!(pool.take(3 << 20).capacity() < 8 << 20);
        drop(pool.shared(Vec::with_capacity(MAX_POOLED_CAPACITY + 1)));
        drop(pool.shared(Vec::with_capacity(100)));
        assert!(pool.free().iter().all(|kept| {
            (MIN_POOLED_CAPACITY..=MAX_POOLED_CAPACITY).contains(&kept.capacity())
        }));
        assert_eq!(
            pool.take(100).capacity(),
            100,
            "small takes leave the pool alone"
        );
        for _ in 0..2 * MAX_POOLED {
            drop(pool.shared(Vec::with_capacity(1 << 20)));
        }
        {
            let free = pool.free();
            assert_eq!(free.len(), MAX_POOLED);
            // Full, it kept the 8 MB buffer over the many 1 MB ones.
            assert!(free.iter().any(|kept| kept.capacity() >= 8 << 20));
        }
        let in_use = pool.shared(pool.take(1 << 20));
        pool.release_idle();
        assert!(pool.free().is_empty());
        drop(in_use);
        assert_eq!(
            pool.free().len(),
            1,
            "a buffer in use at the release still comes back"
        );
    }
}
