//! `rsdfm._codec`: thin PyO3 bindings of the `rsdfm-codec` crate (API: `python/rsdfm/_codec.pyi`).
//!
//! Every argument is checked here or by the crate, once: Python callers hand values straight through.
//! Every heavy call (encode, decode, warp, recording I/O) runs with the GIL released. Contiguous input
//! arrays are read in place while the GIL is released (numpy's read-only borrow is held), so callers must
//! not write to an array from another thread while it is being encoded or warped; a warp's `out=` array
//! is written in place the same way (numpy's writeable borrow held), so nothing may read or write it
//! from another thread until the call returns. Rayon's global pool is built by the first call, with
//! `RAYON_NUM_THREADS` threads if set; from the interpreter's main thread, that thread becomes the pool's
//! first worker (see `build_rayon_pool`).

mod arguments;
mod auth;
mod errors;
mod header;
mod message;
mod pool;
mod recording;
mod warp;

use pyo3::prelude::*;

// What the signed-envelope bindings (`auth.rs`) use of the others.
pub(crate) use errors::{to_py, CodecError};
pub(crate) use pool::detach;

#[pymodule]
fn _codec(m: &Bound<'_, PyModule>) -> PyResult<()> {
    errors::register(m)?;
    m.add_class::<header::PyHeader>()?;
    message::register(m)?;
    warp::register(m)?;
    recording::register(m)?;
    auth::register(m)?;
    Ok(())
}
