//! cmaes (in progress)
