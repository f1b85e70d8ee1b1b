//! AFL++ harness for the `frame_names` target (fuzz/targets.rs).

#[path = "../../targets.rs"]
#[allow(dead_code)]
mod targets;

fn main() {
    afl::fuzz!(|data: &[u8]| targets::frame_names(data));
}
