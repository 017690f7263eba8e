//! `libencoder_estimator`: the encoder-estimator for C and C++ — the
//! server's filters in-process and the shared-memory client — declared in
//! `include/encoder_estimator.h` (C) and `include/encoder_estimator.hpp`
//! (C++). See docs/c-api.md.
//!
//! The calls are in [`ffi`] (a directory the tests compile as a module of
//! their own, since a cdylib has no rlib to link them to).
#![deny(unsafe_op_in_unsafe_fn)]

pub mod ffi;

/// The server's allocator: it counts nothing until a thread is armed, and
/// serves iceoryx2's per-loan and per-sample blocks from a static pool inside
/// `rt::alloc::foreign` on an armed thread (what publish and receive do), so
/// that they make no heap allocation after open.
#[global_allocator]
static GLOBAL: ee::rt::alloc::CountingAllocator = ee::rt::alloc::CountingAllocator;
