//! Data parallelism of the kernels: rayon's parallel iterators with the `parallel` feature, else the
//! same calls on std's sequential iterators, which visit the same chunks in order on the calling thread.
//! Every kernel computes each value from its own chunk alone, so both give the same bits.

#[cfg(feature = "parallel")]
pub(crate) use rayon::{current_num_threads, prelude::*};

#[cfg(not(feature = "parallel"))]
pub(crate) use sequential::*;

#[cfg(not(feature = "parallel"))]
mod sequential {
    use std::ops::Range;
    use std::slice::{Chunks, ChunksMut, Iter};

    /// One thread: the calling one.
    pub(crate) fn current_num_threads() -> usize {
        1
    }

    /// `par_chunks` and `par_iter` of rayon's slices, sequentially.
    pub(crate) trait ParallelSlice<T> {
        fn par_chunks(&self, size: usize) -> Chunks<'_, T>;
        fn par_iter(&self) -> Iter<'_, T>;
    }

    impl<T> ParallelSlice<T> for [T] {
        fn par_chunks(&self, size: usize) -> Chunks<'_, T> {
            self.chunks(size)
        }
        fn par_iter(&self) -> Iter<'_, T> {
            self.iter()
        }
    }

    /// `par_chunks_mut` of rayon's mutable slices, sequentially.
    pub(crate) trait ParallelSliceMut<T> {
        fn par_chunks_mut(&mut self, size: usize) -> ChunksMut<'_, T>;
    }

    impl<T> ParallelSliceMut<T> for [T] {
        fn par_chunks_mut(&mut self, size: usize) -> ChunksMut<'_, T> {
            self.chunks_mut(size)
        }
    }

    /// `into_par_iter` of rayon's ranges, sequentially.
    pub(crate) trait IntoParallelIterator {
        fn into_par_iter(self) -> Range<usize>;
    }

    impl IntoParallelIterator for Range<usize> {
        fn into_par_iter(self) -> Range<usize> {
            self
        }
    }
}
