#!/bin/bash
# Runs every fuzz target under AFL++ for SECONDS (default 1800) at once, outputs in fuzz/out/.
# Usage: fuzz/run-campaign.sh [SECONDS]   (after `cargo afl build --release` in fuzz/)
set -u
cd "$(dirname "$0")"
secs=${1:-1800}
export AFL_NO_UI=1 AFL_SKIP_CPUFREQ=1 AFL_NO_AFFINITY=1 AFL_I_DONT_CARE_ABOUT_MISSING_CRASHES=1
for t in nmea y4m mjpeg frame_names mqtt_command motor_reply config; do
    mkdir -p out
    cargo afl fuzz -V "$secs" -t 2000 -m none -i "corpus/$t" -o "out/$t" -- "target/release/$t" \
        > "out/$t.log" 2>&1 &
done
wait
