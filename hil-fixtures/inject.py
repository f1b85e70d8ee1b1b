#!/usr/bin/env python3
"""Injects a fault into a recorded HIL fixture (a copy) and regenerates its golden trace.

    hil-fixtures/inject.py FAULT SRC DST [--odbot BIN] [options]

SRC is a fixture `odbot record` wrote; DST is created from it (the video, frames.csv, gps.log,
commands.jsonl, fixture.toml), the fault is applied to the inputs only, `fault` in
fixture.toml says what was done, and the golden trace is written by `REGENERATE=1 odbot
replay DST`: golden traces are never edited by hand. Times are seconds from the fixture's
`start_ms`. Faults:

  gps-dropout   --from-s A --to-s B   drop every NMEA line in [A, B): the fix goes stale,
                                      the robot holds, and drives on when lines return
  camera-stall  --from-s A            drop every frame from A on (rows and pictures): the
                                      stale-frame failsafe stops the robot
  nmea-garbage  --from-s A            from A on: every 5th line gets a wrong checksum, every
                                      7th is cut short, binary-ish junk lines in between, and
                                      at A+1 s a receiver restart (0.6 s silence, then 1.5 s of
                                      no-fix GGA/RMC and a boot banner, then fixes again)
  corrupt-frame --frame N             overwrite the N-th picture of frames/ with a PNG
                                      signature followed by garbage (counted and skipped)
"""

import argparse
import os
import re
import shutil
import subprocess
import sys


def nmea_checksum(body):
    c = 0
    for ch in body.encode("ascii", "replace"):
        c ^= ch
    return "%02X" % c


def sentence(body):
    return "$%s*%s" % (body, nmea_checksum(body))


def read_start_ms(dst):
    text = open(os.path.join(dst, "fixture.toml")).read()
    m = re.search(r"^start_ms = (\d+)$", text, re.M)
    if not m:
        sys.exit("inject.py: %s/fixture.toml has no start_ms" % dst)
    return int(m.group(1))


def set_fault(dst, text):
    path = os.path.join(dst, "fixture.toml")
    toml = open(path).read()
    new, n = re.subn(r'^fault = ".*"$', "fault = %s" % quote(text), toml, count=1, flags=re.M)
    if n != 1:
        sys.exit("inject.py: %s has no fault key" % path)
    open(path, "w").write(new)


def quote(s):
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def read_gps(dst):
    rows = []
    for line in open(os.path.join(dst, "gps.log"), encoding="utf-8", errors="replace"):
        line = line.rstrip("\n")
        if line:
            t, body = line.split("\t", 1)
            rows.append((int(t), body))
    return rows


def write_gps(dst, rows):
    with open(os.path.join(dst, "gps.log"), "w") as f:
        for t, body in rows:
            f.write("%d\t%s\n" % (t, body))


def gps_dropout(dst, a_ms, b_ms):
    rows = [r for r in read_gps(dst) if not (a_ms <= r[0] < b_ms)]
    write_gps(dst, rows)


def frame_rows(dst):
    lines = open(os.path.join(dst, "frames.csv")).read().splitlines()
    return lines[0], [tuple(int(x) for x in l.split(",")) for l in lines[1:] if l]


def pictures(dst):
    d = os.path.join(dst, "frames")
    return sorted(os.listdir(d))


def camera_stall(dst, a_ms):
    header, rows = frame_rows(dst)
    pics = pictures(dst)
    keep = [i for i, (_, t) in enumerate(rows) if t < a_ms]
    for i in range(len(keep), len(rows)):
        os.remove(os.path.join(dst, "frames", pics[i]))
    with open(os.path.join(dst, "frames.csv"), "w") as f:
        f.write(header + "\n")
        for i in keep:
            f.write("%d,%d\n" % rows[i])


def nmea_garbage(dst, a_ms):
    rows = read_gps(dst)
    out = []
    restart_at = a_ms + 1000
    silent_to = restart_at + 600
    nofix_to = silent_to + 1500
    n = 0
    banner_done = False
    for t, body in rows:
        if t < a_ms:
            out.append((t, body))
            continue
        if restart_at <= t < silent_to:
            continue  # the receiver is rebooting
        if silent_to <= t < nofix_to:
            if not banner_done:
                out.append((t, sentence("GPTXT,01,01,02,u-blox ag - www.u-blox.com")))
                out.append((t, sentence("GPTXT,01,01,02,ANTSTATUS=INIT")))
                banner_done = True
            if "GGA" in body[:7]:
                out.append((t, sentence("GPGGA,000001.00,,,,,0,00,99.99,,,,,,")))
            elif "RMC" in body[:7]:
                out.append((t, sentence("GPRMC,000001.00,V,,,,,,,010180,,,N")))
            continue
        n += 1
        if n % 5 == 0 and "*" in body:
            head, cks = body.rsplit("*", 1)
            wrong = "%02X" % ((int(cks[:2], 16) ^ 0x5A) & 0xFF) if len(cks) >= 2 else "00"
            out.append((t, head + "*" + wrong))
        elif n % 7 == 0:
            out.append((t, body[: max(8, len(body) // 2)]))
        else:
            out.append((t, body))
        if n % 9 == 0:
            out.append((t, "$\x7f\x01garbage\x02\x03,,,*ZZ"))
            out.append((t, "$GPXYZ,not,a,sentence*00"))
    write_gps(dst, out)


def corrupt_frame(dst, index):
    pics = pictures(dst)
    if not 0 <= index < len(pics):
        sys.exit("inject.py: --frame %d: the fixture has %d pictures" % (index, len(pics)))
    path = os.path.join(dst, "frames", pics[index])
    size = os.path.getsize(path)
    with open(path, "wb") as f:
        # A PNG signature and a deterministic garbage body of the same size.
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(bytes((i * 131 + 7) & 0xFF for i in range(max(0, size - 8))))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("fault", choices=["gps-dropout", "camera-stall", "nmea-garbage", "corrupt-frame"])
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--odbot", default="target/release/odbot")
    p.add_argument("--from-s", type=float, default=1.0)
    p.add_argument("--to-s", type=float, default=2.5)
    p.add_argument("--frame", type=int, default=5)
    a = p.parse_args()
    if os.path.exists(a.dst):
        shutil.rmtree(a.dst)
    shutil.copytree(a.src, a.dst, ignore=shutil.ignore_patterns("expected", "README*"))
    start = read_start_ms(a.dst)
    from_ms = start + int(round(a.from_s * 1000))
    if a.fault == "gps-dropout":
        gps_dropout(a.dst, from_ms, start + int(round(a.to_s * 1000)))
        what = "gps.log lines from %.1f s to %.1f s removed" % (a.from_s, a.to_s)
    elif a.fault == "camera-stall":
        camera_stall(a.dst, from_ms)
        what = "frames from %.1f s on removed" % a.from_s
    elif a.fault == "nmea-garbage":
        nmea_garbage(a.dst, from_ms)
        what = "from %.1f s: bad checksums, cut lines, junk; receiver restart at %.1f s" % (
            a.from_s, a.from_s + 1.0)
    else:
        corrupt_frame(a.dst, a.frame)
        what = "picture %d of frames/ overwritten with garbage" % a.frame
    set_fault(a.dst, "inject.py %s: %s" % (a.fault, what))
    env = dict(os.environ, REGENERATE="1")
    r = subprocess.run([a.odbot, "replay", a.dst], env=env)
    sys.exit(r.returncode)


if __name__ == "__main__":
    main()
