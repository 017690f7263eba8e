//! Client library (sources and consumers). TODO(issue 4).
