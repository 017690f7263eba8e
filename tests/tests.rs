//! The one integration-test binary (`autotests = false`).

mod bench;
mod clients;
mod design;
mod evaluate;
mod fuzz_frame;
mod observe;
mod reliability;
mod serve;
mod util;
