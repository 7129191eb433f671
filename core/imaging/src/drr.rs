//! drr (in progress)
