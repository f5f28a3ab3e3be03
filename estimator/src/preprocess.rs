//! Preprocessing of recorded runs: time alignment and resampling, the spectral check, frames
//! and dead reckoning, flagging invalid values. (Being written.)
