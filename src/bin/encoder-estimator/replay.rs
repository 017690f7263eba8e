//! `evaluate --replay`: the filters offline on a recorded samples stream.
