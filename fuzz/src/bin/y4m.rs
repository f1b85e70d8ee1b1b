//! AFL++ harness for the `y4m` target (fuzz/targets.rs).

#[path = "../../targets.rs"]
#[allow(dead_code)]
mod targets;

fn main() {
    afl::fuzz!(|data: &[u8]| targets::y4m(data));
}
