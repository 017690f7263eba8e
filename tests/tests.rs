//! The one integration-test binary (`autotests = false`).

mod bench;
mod clients;
mod design;
mod evaluate;
mod serve;
mod util;
