//! The one integration-test binary (`autotests = false`).

mod bench;
mod clients;
mod design;
mod evaluate;
mod fuzz_frame;
mod reliability;
mod remote;
mod serve;
mod util;
