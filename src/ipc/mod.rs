//! Shared-memory interface: the wire ABI ([`abi`]), service names, and the
//! client library ([`client`]) that sources and consumers use.

pub mod abi;
pub mod client;
pub mod services;
