#!/usr/bin/env bash
# Checks the example broker config against a real mosquitto: starts it from mosquitto.conf and
# acl (ports and paths moved to a temporary directory), then asserts that only the operator and
# the supervisor can command a robot, that only the supervisor can release an e-stop
# (cmd/estop/release), that a robot can publish its own outputs but neither commands nor
# another robot's topics, and that anonymous clients and wrong passwords are refused. Needs the
# Debian packages mosquitto and mosquitto-clients.
# With ODBOT_BIN (the daemon binary; .ci/mqtt-scenario passes it) it also runs `odbot run` as
# robot 7 against that broker: the operator engages an e-stop, its release on cmd/estop is
# refused by the robot (command_rejected), its release on cmd/estop/release is dropped by the
# broker (the robot stays in estop), the supervisor's release holds the robot.
# Stops every process it started by its PID.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
dir=$(mktemp -d /tmp/odbot-mosquitto.XXXXXX)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
broker_pid=
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
    if [ -n "$broker_pid" ]; then kill "$broker_pid" 2>/dev/null || true; wait "$broker_pid" 2>/dev/null || true; fi
    rm -rf "$dir"
}
trap cleanup EXIT

sed -e "s#^listener 1883 127.0.0.1#listener $port 127.0.0.1#" \
    -e "s#/run/mosquitto/odbot.sock#$dir/odbot.sock#" \
    -e "s#/etc/mosquitto/odbot.passwd#$dir/passwd#" \
    -e "s#/etc/mosquitto/odbot.acl#$dir/acl#" \
    -e "s#/var/lib/mosquitto/#$dir/#" "$here/mosquitto.conf" > "$dir/mosquitto.conf"
cp "$here/acl" "$dir/acl"
mosquitto_passwd -c -b "$dir/passwd" operator op-secret
mosquitto_passwd -b "$dir/passwd" supervisor sup-secret
mosquitto_passwd -b "$dir/passwd" odbot-7 robot-secret
chmod 0600 "$dir/passwd"
# mosquitto started as root drops to the mosquitto user, which must read its files.
if [ "$(id -u)" = 0 ] && id mosquitto >/dev/null 2>&1; then chown -R mosquitto: "$dir"; chmod 0755 "$dir"; fi

mosquitto -c "$dir/mosquitto.conf" > "$dir/broker.log" 2>&1 &
broker_pid=$!
for _ in $(seq 50); do
    mosquitto_pub -p "$port" -u operator -P op-secret -t odbot/ping -m x 2>/dev/null && break
    sleep 0.1
done

op=(-p "$port" -u operator -P op-secret)
sup=(-p "$port" -u supervisor -P sup-secret)
robot=(-p "$port" -u odbot-7 -P robot-secret)
timeout 3 mosquitto_sub "${robot[@]}" -i odbot-7 -t 'odbot/7/cmd/#' -v > "$dir/robot.out" &
robot_sub=$!
timeout 3 mosquitto_sub "${op[@]}" -t 'odbot/#' -v > "$dir/operator.out" &
op_sub=$!
sleep 0.5
mosquitto_pub "${op[@]}" -q 1 -t odbot/7/cmd/estop -m engage
# A denied publish: the broker acknowledges it and drops it (the client cannot tell).
op_release_status=0
mosquitto_pub "${op[@]}" -q 1 -t odbot/7/cmd/estop/release -m release-by-operator || op_release_status=$?
mosquitto_pub "${sup[@]}" -q 1 -t odbot/7/cmd/estop/release -m release
mosquitto_pub "${sup[@]}" -q 1 -t odbot/7/cmd/mode -m hold
mosquitto_pub "${robot[@]}" -i odbot-7-forge -q 1 -t odbot/7/cmd/estop -m forged-by-robot
mosquitto_pub "${robot[@]}" -i odbot-7-out -q 1 -t odbot/7/status -m online-from-robot
mosquitto_pub "${robot[@]}" -i odbot-7-forge -q 1 -t odbot/8/status -m forged-other-robot
# The robot's own daemon comes in through the Unix socket (mqtt.host in config/odbot.toml).
mosquitto_pub --unix "$dir/odbot.sock" -u odbot-7 -P robot-secret -i odbot-7-unix -q 1 -t odbot/7/telemetry -m over-the-socket
anonymous=ok; mosquitto_pub -p "$port" -q 1 -t odbot/7/cmd/estop -m anonymous 2>/dev/null || anonymous=refused
wrong=ok; mosquitto_pub -p "$port" -u operator -P wrong -q 1 -t odbot/7/cmd/estop -m bad-password 2>/dev/null || wrong=refused
wait "$robot_sub" "$op_sub" || true

fail=0
check() { if eval "$2"; then echo "ok: $1"; else echo "FAIL: $1"; fail=1; fi; }
check "the robot receives the operator's e-stop" 'grep -qx "odbot/7/cmd/estop engage" "$dir/robot.out"'
check "the operator cannot release an e-stop (dropped by the broker)" '! grep -q release-by-operator "$dir/robot.out"'
check "the broker acknowledges the denied publish all the same (mosquitto_pub exit 0)" '[ "$op_release_status" = 0 ]'
check "the supervisor can release an e-stop" 'grep -qx "odbot/7/cmd/estop/release release" "$dir/robot.out"'
check "the supervisor can command a mode" 'grep -qx "odbot/7/cmd/mode hold" "$dir/robot.out"'
check "the robot receives nothing else" '[ "$(wc -l < "$dir/robot.out")" -eq 3 ]'
check "the robot may publish its status" 'grep -qx "odbot/7/status online-from-robot" "$dir/operator.out"'
check "the robot reaches the broker through its Unix socket" 'grep -qx "odbot/7/telemetry over-the-socket" "$dir/operator.out"'
check "a robot cannot publish commands" '! grep -q forged-by-robot "$dir/operator.out"'
check "a robot cannot publish for another robot" '! grep -q forged-other-robot "$dir/operator.out"'
check "anonymous clients are refused" '[ "$anonymous" = refused ]'
check "a wrong password is refused" '[ "$wrong" = refused ]'
[ "$fail" = 0 ] || exit 1

[ -n "${ODBOT_BIN:-}" ] || exit 0
echo "== the daemon as robot 7 behind this ACL ($ODBOT_BIN)"
# Waits up to $2 seconds for a line matching the regex $1 in file $3.
wait_for() {
    for _ in $(seq $(($2 * 20))); do grep -qE "$1" "$3" 2>/dev/null && return 0; sleep 0.05; done
    return 1
}
# The same, for lines after the first $4 of the file (what happened since).
wait_new() {
    for _ in $(seq $(($2 * 20))); do tail -n +"$(($4 + 1))" "$3" 2>/dev/null | grep -qE "$1" && return 0; sleep 0.05; done
    return 1
}
printf %s robot-secret > "$dir/robot-password"
timeout 60 mosquitto_sub "${op[@]}" -v -t odbot/7/events > "$dir/events.out" &
pids+=($!)
timeout 60 mosquitto_sub "${op[@]}" -t odbot/7/telemetry > "$dir/telemetry.out" &
pids+=($!)
sleep 0.3
"$ODBOT_BIN" run --set robot.id=7 --set mqtt.enabled=true --set mqtt.port="$port" \
    --set mqtt.username=odbot-7 --set mqtt.password_file="$dir/robot-password" \
    --set mqtt.release_on_own_topic=true --set mqtt.telemetry_hz=10 \
    --set mission.exit_on_complete=false --set motor.backend=mock \
    --set log.summary_period_s=0 > "$dir/daemon.log" 2>&1 &
daemon_pid=$!
pids+=("$daemon_pid")
dfail() { echo "FAIL: $*"; tail -n 20 "$dir/daemon.log"; tail -n 5 "$dir/events.out"; exit 1; }
wait_for '"mode":"auto"' 15 "$dir/telemetry.out" || dfail "robot 7 never reached auto"
mosquitto_pub "${op[@]}" -q 1 -t odbot/7/cmd/estop -m engage
wait_for '"mode":"estop"' 3 "$dir/telemetry.out" || dfail "the operator's e-stop did not latch"
echo "ok: the operator's engage latches"
mosquitto_pub "${op[@]}" -q 1 -t odbot/7/cmd/estop -m release
wait_for 'command_rejected.*cmd/estop: e-stop release is accepted only on cmd/estop/release' 3 "$dir/events.out" \
    || dfail "the robot did not refuse a release on cmd/estop"
echo "ok: a release on cmd/estop is refused by the robot (command_rejected)"
mosquitto_pub "${op[@]}" -q 1 -t odbot/7/cmd/estop/release -m release
sleep 1
tail -n 3 "$dir/telemetry.out" | grep -q '"mode":"estop"' || dfail "the operator's release on cmd/estop/release reached the robot"
echo "ok: the operator's release on cmd/estop/release is dropped by the broker: still estop"
seen=$(wc -l < "$dir/telemetry.out")
mosquitto_pub "${sup[@]}" -q 1 -t odbot/7/cmd/estop/release -m release
wait_new '"mode":"hold"' 3 "$dir/telemetry.out" "$seen" || dfail "the supervisor's release did not reach the robot"
echo "ok: the supervisor's release holds the robot"
kill -TERM "$daemon_pid"
status=0
wait "$daemon_pid" || status=$?
[ "$status" = 0 ] || dfail "odbot exited with status $status after SIGTERM"
echo "ok: roles hold end to end"
