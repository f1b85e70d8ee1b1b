//! AFL++ harness for the `motor_reply` target (fuzz/targets.rs).

#[path = "../../targets.rs"]
#[allow(dead_code)]
mod targets;

fn main() {
    afl::fuzz!(|data: &[u8]| targets::motor_reply(data));
}
