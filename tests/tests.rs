//! The one integration-test binary (`autotests = false`).

mod clients;
mod evaluate;
mod serve;
mod util;
