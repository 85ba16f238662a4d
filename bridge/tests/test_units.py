"""Unit tests of the parts that need no murmur: the frame encoder and the LiDAR.

    python -m unittest discover -s bridge/tests
"""

import math
import os
import sys
import unittest

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from murmur_bridge import lidar  # noqa: E402
from murmur_bridge.protocol import Command, FrameHeader, FrameLayout  # noqa: E402


def dense_rays(p, circles, segments, range_, rays=60):
    """Minimum over many rays per sector of the first hit (an upper bound of the exact)."""
    out = np.full(32, range_)
    d = 2 * math.pi / 32
    for k in range(32):
        for m in range(rays + 1):
            a = (k - 0.5) * d + d * m / rays
            u = np.array([math.cos(a), math.sin(a)])
            for cx, cy, r in circles:
                c = np.array([cx, cy]) - p
                b = u @ c
                disc = b * b - (c @ c - r * r)
                if disc >= 0 and b - math.sqrt(disc) > 0:
                    out[k] = min(out[k], b - math.sqrt(disc))
            for (ax, ay), (bx, by) in segments:
                a0 = np.array([ax, ay]) - p
                e = np.array([bx - ax, by - ay])
                den = u[0] * e[1] - u[1] * e[0]
                if abs(den) < 1e-12:
                    continue
                t = (a0[0] * e[1] - a0[1] * e[0]) / den
                s = (a0[0] * u[1] - a0[1] * u[0]) / den
                if t > 0 and 0 <= s <= 1:
                    out[k] = min(out[k], t)
    return out


class FrameLayoutTest(unittest.TestCase):
    def test_offsets_as_the_c_header(self):
        lay = FrameLayout(128, 1)
        self.assertEqual(lay.words, 128 * 36 + 4 + 64 + 32)
        lay = FrameLayout(5, 3)
        self.assertEqual((lay.v, lay.lidar, lay.targets, lay.flock), (10, 20, 180, 192))
        self.assertEqual((lay.status, lay.words), (195, 197))

    def test_round_trip_and_padding(self):
        rng = np.random.default_rng(1)
        n, f = 5, 2
        st = dict(
            p=rng.normal(size=(n, 2)).astype(np.float32),
            v=rng.normal(size=(n, 2)).astype(np.float32),
            lidar=rng.uniform(0, 2, size=(n, 32)).astype(np.float32),
            targets=rng.normal(size=(f, 4)).astype(np.float32),
            flock=np.array([0, 1, 1, 0, 1], np.uint16),
            status=np.array([0, 1, 2, 4, 7], np.uint8),
        )
        lay = FrameLayout(n, f)
        out = np.full(lay.words, 0xDEADBEEF, np.uint32)
        lay.write(out, **st)
        back = lay.read(out)
        for k, v in st.items():
            np.testing.assert_array_equal(back[k], v)
        # Padding after the last flock id and status byte is zero.
        self.assertEqual(out[lay.status - 1] >> 16, 0)
        self.assertEqual(out[lay.words - 1] >> 8, 0)

    def test_message_sizes(self):
        import ctypes

        self.assertEqual(ctypes.sizeof(FrameHeader), 48)
        self.assertEqual(ctypes.sizeof(Command), 56)
        self.assertEqual(Command.accel.offset, 16)
        self.assertEqual(FrameHeader.stamp_ns.offset, 32)


class LidarTest(unittest.TestCase):
    def test_exact_against_dense_rays(self):
        rng = np.random.default_rng(7)
        circles = np.array([[1.0, 0.3, 0.4], [-0.8, -1.1, 0.3], [0.2, 1.4, 0.25]])
        square = np.array([[-1.6, 0.4], [-1.0, 0.4], [-1.0, 1.0], [-1.6, 1.0]])
        u = np.array([[0.5, -1.8], [1.7, -1.8], [1.7, -0.6], [1.4, -0.6], [1.4, -1.5], [0.8, -1.5], [0.8, -0.6], [0.5, -0.6]])
        segs = np.concatenate([lidar.polygon_edges(square), lidar.polygon_edges(u)])
        for _ in range(3):
            p = rng.uniform(-0.3, 0.3, size=2)
            exact = lidar.scan(p[None], np.zeros(1), 0.15, 2.0, circles, segs, [square, u])[0]
            dense = dense_rays(p, circles, segs, 2.0)
            self.assertTrue(np.all(exact <= dense + 1e-9), (exact, dense))
            self.assertLess(np.max(dense - exact), 0.01)

    def test_other_flocks_are_disks_and_own_flock_is_not(self):
        p = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        s = lidar.scan(p, np.array([0, 1, 0]), 0.15, 2.0, np.zeros((0, 3)), np.zeros((0, 2, 2)))
        self.assertAlmostEqual(s[0, 0], 0.85, places=6)  # robot 1 (other flock) at azimuth 0
        self.assertEqual(s[0, 8], 2.0)  # robot 2 (same flock) at azimuth pi/2: not seen
        self.assertAlmostEqual(s[2, 28], math.hypot(1, 1) - 0.15, places=2)

    def test_inside_sees_zero(self):
        sq = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        s = lidar.scan(np.zeros((1, 2)), np.zeros(1), 0.15, 2.0, np.zeros((0, 3)), lidar.polygon_edges(sq), [sq])
        self.assertTrue(np.all(s == 0))


if __name__ == "__main__":
    unittest.main()
