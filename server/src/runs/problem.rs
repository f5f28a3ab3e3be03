//! Estimation problems built from runs (thesis variations). OWNER: runs engineer.
