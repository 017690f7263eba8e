//! Shared-memory interface: the wire ABI ([`abi`]), service names
//! ([`services`]), the service QoS contract and port helpers ([`qos`]), their
//! errors ([`error`]), and the client library ([`client`]) that sources and consumers use.

pub mod abi;
pub mod client;
pub mod error;
pub mod qos;
pub mod services;
