//! The one integration-test binary (`autotests = false`).

mod bench;
mod clients;
mod design;
mod edges;
mod evaluate;
mod fuzz_frame;
mod reliability;
mod serve;
mod util;
