//! Latency histograms, deadline accounting, export. TODO(issue 5).
