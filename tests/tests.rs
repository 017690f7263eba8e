//! The one integration-test binary (`autotests = false`).

mod clients;
mod evaluate;
mod fuzz_frame;
mod reliability;
mod util;
