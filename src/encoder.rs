//! Motion profiles and exact encoder quantisation. TODO(issue 2).
