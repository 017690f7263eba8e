//! The C library's tests, one integration binary: the exported calls are
//! compiled here from `src/ffi/` (a cdylib has no rlib to link a Rust test
//! to) and called through their C signatures, with raw pointers as a C
//! caller passes them; the C and C++ examples are built with `cc`/`c++`
//! against an installed copy of the library and run against `serve`.
//!
//! The processes of these tests (a server, the examples) run under the Rust
//! suite's `rt_lock` (`tests/util.rs`, shared), one test at a time.

// `tests/util.rs` names the Rust library by its own name.
extern crate ee as encoder_estimator;

#[allow(dead_code)]
#[path = "../src/ffi/mod.rs"]
mod ffi;
#[path = "../../tests/util.rs"]
mod util;

mod c;
mod deb;
mod examples;
mod header;
mod processor;
mod record;
mod shm;
mod syscalls;

/// The library's allocator (as `src/lib.rs` installs it in the cdylib): it
/// counts the allocations of armed threads and serves iceoryx2's blocks
/// inside the library's publish and receive from its static pool.
#[global_allocator]
static GLOBAL: ee::rt::alloc::CountingAllocator = ee::rt::alloc::CountingAllocator;
