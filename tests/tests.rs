//! The one integration-test binary (`autotests = false`).

mod bench;
mod clients;
mod control;
mod design;
mod disturbance;
mod docs;
mod edges;
mod evaluate;
mod faults;
mod first_hour;
mod fuzz_frame;
mod golden;
mod inputs;
mod observe;
mod offline_disturbance;
mod prometheus;
mod real_encoder;
mod reliability;
mod remote;
mod serve;
mod util;
