//! The one integration-test binary (`autotests = false`).

mod bench;
mod clients;
mod evaluate;
mod util;
