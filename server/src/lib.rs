//! commonfate server: HTTP API, interaction store, labeling, model training and serving, evaluation.
