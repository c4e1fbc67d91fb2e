#!/usr/bin/env python3
"""Writes the peer-made GNSS fixtures of io-bridge/tests/fixtures/ with pyubx2 (an
independent UBX implementation): `pip install pyubx2==1.4.0`, then run from the repo
root. The files are committed; this script documents how they were made.

- pyubx2-pvt-frozen-utc.ubx: 20 NAV-PVT + NAV-RELPOSNED epochs at 10 Hz whose UTC
  fields stay at 12:00:00.000 with validTime set while iTOW advances (the stream that
  gave 1 sample of 50 when epochs were matched on UTC).
- pyubx2-pvt-no-utc.ubx: the same epochs with validDate/validTime clear and UTC
  fields zero (a receiver before its first time fix).
"""
from pyubx2 import UBXMessage

ITOW0 = 129_618_000  # Tuesday 12:00:00 GPS = 11:59:42 UTC with 18 leap seconds


def epoch(k, utc_valid):
    itow = ITOW0 + 100 * k
    pvt = UBXMessage(
        "NAV", "NAV-PVT", 0,
        iTOW=itow, year=2026 if utc_valid else 0, month=12 if utc_valid else 0,
        day=15 if utc_valid else 0, hour=12 if utc_valid else 0, min=0, second=0,
        validDate=int(utc_valid), validTime=int(utc_valid), fullyResolved=int(utc_valid),
        fixType=3, gnssFixOk=1, diffSoln=1, carrSoln=2, numSV=22,
        lon=108.9422, lat=34.2611, height=400000, hMSL=400000, hAcc=14, vAcc=20,
        gSpeed=25, headMot=90.0, pDOP=0.9,
    )
    rel = UBXMessage(
        "NAV", "NAV-RELPOSNED", 0,
        version=1, iTOW=itow, relPosN=0, relPosE=200, relPosLength=200,
        relPosHeading=90.0, accHeading=0.5, gnssFixOK=1, diffSoln=1, relPosValid=1,
        carrSoln=2, isMoving=1, relPosHeadingValid=1,
    )
    return pvt.serialize() + rel.serialize()


for name, valid in [("pyubx2-pvt-frozen-utc.ubx", True), ("pyubx2-pvt-no-utc.ubx", False)]:
    with open(f"io-bridge/tests/fixtures/{name}", "wb") as f:
        for k in range(20):
            f.write(epoch(k, valid))
    print(name)
