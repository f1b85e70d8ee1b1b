#!/usr/bin/env bash
# Checks the example broker config against a real mosquitto: starts it from mosquitto.conf and
# acl (ports and paths moved to a temporary directory), then asserts that only the operator can
# command a robot, that a robot can publish its own outputs but neither commands nor another
# robot's topics, and that anonymous clients and wrong passwords are refused. Needs the
# Debian packages mosquitto and mosquitto-clients. Stops the broker it started by its PID.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
dir=$(mktemp -d /tmp/odbot-mosquitto.XXXXXX)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
broker_pid=
cleanup() {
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
robot=(-p "$port" -u odbot-7 -P robot-secret)
timeout 3 mosquitto_sub "${robot[@]}" -i odbot-7 -t 'odbot/7/cmd/#' -v > "$dir/robot.out" &
robot_sub=$!
timeout 3 mosquitto_sub "${op[@]}" -t 'odbot/#' -v > "$dir/operator.out" &
op_sub=$!
sleep 0.5
mosquitto_pub "${op[@]}" -q 1 -t odbot/7/cmd/estop -m engage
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
check "the robot receives nothing else" '[ "$(wc -l < "$dir/robot.out")" -eq 1 ]'
check "the robot may publish its status" 'grep -qx "odbot/7/status online-from-robot" "$dir/operator.out"'
check "the robot reaches the broker through its Unix socket" 'grep -qx "odbot/7/telemetry over-the-socket" "$dir/operator.out"'
check "a robot cannot publish commands" '! grep -q forged-by-robot "$dir/operator.out"'
check "a robot cannot publish for another robot" '! grep -q forged-other-robot "$dir/operator.out"'
check "anonymous clients are refused" '[ "$anonymous" = refused ]'
check "a wrong password is refused" '[ "$wrong" = refused ]'
exit "$fail"
