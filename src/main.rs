//! `odbot`: command-line entry point.
fn main() {}
