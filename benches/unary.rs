//! Criterion benchmark: TODO.
fn main() {}
