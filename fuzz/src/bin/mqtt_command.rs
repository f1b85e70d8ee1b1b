//! AFL++ harness for the `mqtt_command` target (fuzz/targets.rs).

#[path = "../../targets.rs"]
#[allow(dead_code)]
mod targets;

fn main() {
    afl::fuzz!(|data: &[u8]| targets::mqtt_command(data));
}
