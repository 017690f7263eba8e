//! Shared-memory interface: the wire ABI ([`abi`]), service names
//! ([`services`]), the service QoS contract and port helpers ([`qos`]), and
//! the client library ([`client`]) that sources and consumers use.

pub mod abi;
pub mod client;
pub mod qos;
pub mod services;
