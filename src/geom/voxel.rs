//! Voxel keys: integer cell coordinates packed in one u64 (three 21-bit fields) and hashed by
//! one multiply, which is what lets the ray tracer and the back-projection do hundreds of
//! millions of lookups (reference `pointmap.h` keys its voxel hash the same way).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// A multiply-shift hasher for packed voxel keys.
#[derive(Default, Clone, Copy)]
pub(crate) struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ *b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = (k ^ (k >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ self.0;
        self.0 ^= self.0 >> 32;
    }
}

pub(crate) type KeyMap<V> = HashMap<u64, V, BuildHasherDefault<KeyHasher>>;

/// Packs integer cell coordinates (each within ±2^20) into one key.
#[inline]
pub(crate) fn pack(c: [i32; 3]) -> u64 {
    let m = (1u64 << 21) - 1;
    ((c[0] as u64 & m) << 42) | ((c[1] as u64 & m) << 21) | (c[2] as u64 & m)
}

/// Floor without a libm call (baseline x86-64 has no SSE4.1 rounding instruction).
#[inline]
pub(crate) fn ffloor(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x { i - 1 } else { i }
}

#[inline]
pub(crate) fn cell(p: [f32; 3], inv: f32) -> [i32; 3] {
    [ffloor(p[0] * inv), ffloor(p[1] * inv), ffloor(p[2] * inv)]
}

#[inline]
pub(crate) fn d2(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}
