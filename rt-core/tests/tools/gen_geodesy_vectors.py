"""Generate the independent reference vectors of rt-core/tests/geodesy.rs.

Uses PROJ through pyproj (`pip install pyproj`): EPSG:4979 (WGS 84 geographic 3D)
to EPSG:4978 (WGS 84 geocentric), and the PROJ `topocentric` conversion for ENU.
Prints Rust array literals to paste into the test.
"""
import pyproj
from pyproj import Transformer

print(f"// PROJ via pyproj {pyproj.__version__} (PROJ {pyproj.proj_version_str})")

lla_to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
points = [
    (34.0300, 113.8500, 85.0),      # Xuchang, Henan (seed 000 test site)
    (-33.8688, 151.2093, 40.0),     # southern / eastern
    (40.4168, -3.7038, 667.0),      # northern / western
    (-54.8019, -68.3030, 10.0),     # southern / western
    (78.2232, 15.6267, 500.0),      # high latitude
    (0.0, 0.0, 0.0),                # equator / prime meridian
    (89.9, 45.0, -20.0),            # near pole, below ellipsoid
]
print("const ECEF_VECTORS: [([f64; 3], [f64; 3]); %d] = [" % len(points))
for lat, lon, h in points:
    x, y, z = lla_to_ecef.transform(lon, lat, h)
    print(f"    ([{lat:.4f}, {lon:.4f}, {h:.1f}], [{x:.4f}, {y:.4f}, {z:.4f}]),")
print("];")

lat0, lon0, h0 = 34.0300, 113.8500, 85.0
topo = Transformer.from_pipeline(
    "+proj=pipeline +step +proj=axisswap +order=2,1 +step +proj=unitconvert +xy_in=deg +xy_out=rad "
    "+step +proj=cart +ellps=WGS84 "
    f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0} +lon_0={lon0} +h_0={h0}"
)
targets = [
    (34.0300, 113.8500, 85.0),
    (34.0600, 113.8800, 90.0),    # NE
    (34.0600, 113.8200, 80.0),    # NW
    (34.0000, 113.8200, 70.0),    # SW
    (34.0000, 113.8800, 100.0),   # SE
    (34.0750, 113.8500, 85.0),    # ~5 km north
    (34.0300, 113.9042, 85.0),    # ~5 km east
]
print("const ENU_VECTORS: [([f64; 3], [f64; 3]); %d] = [" % len(targets))
for lat, lon, h in targets:
    e, n, u = topo.transform(lat, lon, h)
    print(f"    ([{lat:.4f}, {lon:.4f}, {h:.1f}], [{e:.4f}, {n:.4f}, {u:.4f}]),")
print("];")
