//! Metrics, the dataset evaluator and the synthetic scene generator.
