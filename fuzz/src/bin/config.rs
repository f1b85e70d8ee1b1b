//! AFL++ harness for the `config` target (fuzz/targets.rs).

#[path = "../../targets.rs"]
#[allow(dead_code)]
mod targets;

fn main() {
    afl::fuzz!(|data: &[u8]| targets::config(data));
}
