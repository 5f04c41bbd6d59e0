//! Neural networks and schedulers (burn).
