//! The thesis' baselines. OWNER: baselines helper.
