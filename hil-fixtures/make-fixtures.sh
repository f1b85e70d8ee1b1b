#!/bin/sh
# Re-records every HIL fixture from the simulator with the project's own tools:
#   cargo build --release && hil-fixtures/make-fixtures.sh
# `odbot record` runs the live daemon in the simulator and writes the golden trace by replaying
# the recording; the fault fixtures are a short recording with one fault injected by
# hil-fixtures/inject.py, which regenerates their golden traces with `REGENERATE=1 odbot replay`.
# Low frame rate (5 fps; the 250 ms stale-frame failsafe needs more than 4) keeps them small.
set -eu
cd "$(dirname "$0")/.."
B=${ODBOT:-target/release/odbot}
F=hil-fixtures
S="--set camera.fps=5 --set log.summary_period_s=0 --set log.level=warn"
BASE=$(mktemp -d)
trap 'rm -rf "$BASE"' EXIT

one_line() { printf '%s\n' "$2" > "$F/$1/README.md"; }

$B record --out $F/table6 $S --duration-s 25 \
  --description "Thesis Table 6: approach, avoidance to the right, target reached"
one_line table6 "Thesis Table 6 in the simulator: the robot approaches the 0.60 m barrel, turns right above presence 0.55 and drives on to the target (mission complete)."

$B record --out $F/two-obstacles $S --duration-s 25 --set sim.scenario=config/scenarios/two-obstacles.toml \
  --description "Two waypoints, one obstacle on each leg"
one_line two-obstacles "A two-waypoint mission (config/scenarios/two-obstacles.toml) with a barrel on each leg: each is avoided to the right (presence above 0.55 at 0.8 s and at 9.4 s), and both waypoints are reached (mission complete)."

$B record --out $F/estop $S --duration-s 4.0 --commands $F/scripts/estop.jsonl \
  --description "E-stop at 1.5 s, release at 2.5 s (hold), auto again at 3.0 s"
one_line estop "Operator commands over MQTT (commands.jsonl, played from scripts/estop.jsonl): e-stop engaged at 1.5 s stops the robot, release leaves it in hold, cmd/mode auto at 3.0 s drives on."

$B record --out "$BASE/base" $S --duration-s 4.0 --description "Table 6, the first 4 s"

python3 $F/inject.py gps-dropout "$BASE/base" $F/gps-dropout --odbot "$B" --from-s 1.0 --to-s 2.5
one_line gps-dropout "No NMEA lines from 1.0 s to 2.5 s (inject.py gps-dropout): the fix goes stale, the robot holds (fix_stale), and drives on when fixes return."

python3 $F/inject.py camera-stall "$BASE/base" $F/camera-stall --odbot "$B" --from-s 2.0
one_line camera-stall "No frames after 2.0 s (inject.py camera-stall): the stale-frame failsafe stops the robot (frame_stale) while GPS goes on."

python3 $F/inject.py nmea-garbage "$BASE/base" $F/nmea-garbage --odbot "$B" --from-s 0.3
one_line nmea-garbage "From 0.3 s bad checksums, cut sentences and junk lines, then a receiver restart at 1.3 s (silence, boot banner, no-fix sentences): junk is rejected, the robot holds without a fix and drives on after."

python3 $F/inject.py corrupt-frame "$BASE/base" $F/corrupt-frame --odbot "$B" --frame 8
one_line corrupt-frame "Picture 8 of the video is garbage (inject.py corrupt-frame): replay counts and skips it as the daemon does, the robot drives on."

du -sh $F
