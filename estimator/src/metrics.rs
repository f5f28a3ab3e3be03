//! Accuracy metrics as the thesis reports them. OWNER: baselines helper.
