//! The JSON problem format (docs/problem-format.md): structured form and reference form. OWNER: format helper.
