//! The real-time loop. TODO(issue 5).
