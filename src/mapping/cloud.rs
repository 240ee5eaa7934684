//! The merged map: voxel centroids in `w` (ENU, metres from the origin) with colour and the
//! scalar fields of Fig. 15: GRVI and height above ground.

use super::voxel::Voxel;

#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapCloud {
    pub positions: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
    /// Green-Red Vegetation Index (G-R)/(G+R) of the voxel's mean colour, 0 when G+R = 0.
    pub grvi: Vec<f32>,
    /// Height above the ground estimate, metres.
    pub height: Vec<f32>,
}

/// Ground estimate: per `GROUND_CELL_M` cell the `GROUND_PERCENTILE` of z, then the lowest of
/// those within `GROUND_WINDOW_CELLS` cells around (under a canopy the cameras may see no
/// ground in a cell; a neighbour between the rows does).
pub const GROUND_CELL_M: f64 = 0.25;
pub const GROUND_PERCENTILE: f64 = 0.02;
pub const GROUND_WINDOW_CELLS: i64 = 4;

pub fn grvi(rgb: [u8; 3]) -> f32 {
    let (r, g) = (rgb[0] as f32, rgb[1] as f32);
    if r + g == 0.0 {
        0.0
    } else {
        (g - r) / (g + r)
    }
}

impl MapCloud {
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The cloud of a voxel grid of `size` metres. Each centroid is rounded to f32 inside its
    /// own voxel (as a reader computes `floor(x / size)`), so no two points share a voxel.
    pub fn from_voxels(voxels: &[Voxel], size: f64) -> MapCloud {
        let positions: Vec<[f32; 3]> = voxels.iter().map(|v| [0, 1, 2].map(|k| f32_in_voxel(v.position[k], v.index[k], size))).collect();
        let rgb: Vec<[u8; 3]> = voxels.iter().map(|v| v.rgb).collect();
        let grvi = rgb.iter().map(|c| grvi(*c)).collect();
        let height = height_above_ground(&positions);
        MapCloud { positions, rgb, grvi, height }
    }

    /// Axis-aligned bounds (min, max); zeros when empty.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        if self.positions.is_empty() {
            return ([0.0; 3], [0.0; 3]);
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in &self.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        (lo, hi)
    }
}

fn f32_in_voxel(x: f64, index: i64, size: f64) -> f32 {
    let mut f = x as f32;
    for _ in 0..64 {
        let i = (f as f64 / size).floor() as i64;
        if i == index {
            break;
        }
        f = if i < index { f.next_up() } else { f.next_down() };
    }
    f
}

/// Height of each point above the ground estimate (see [`GROUND_CELL_M`]).
pub fn height_above_ground(positions: &[[f32; 3]]) -> Vec<f32> {
    use std::collections::HashMap;
    let cell = |p: &[f32; 3]| ((p[0] as f64 / GROUND_CELL_M).floor() as i64, (p[1] as f64 / GROUND_CELL_M).floor() as i64);
    let mut cells: HashMap<(i64, i64), Vec<f32>> = HashMap::new();
    for p in positions {
        cells.entry(cell(p)).or_default().push(p[2]);
    }
    let low: HashMap<(i64, i64), f32> = cells
        .into_iter()
        .map(|(k, mut zs)| {
            let i = ((zs.len() - 1) as f64 * GROUND_PERCENTILE).round() as usize;
            let (_, z, _) = zs.select_nth_unstable_by(i, f32::total_cmp);
            (k, *z)
        })
        .collect();
    let w = GROUND_WINDOW_CELLS;
    let mut ground: HashMap<(i64, i64), f32> = HashMap::with_capacity(low.len());
    for &(i, j) in low.keys() {
        let mut g = f32::INFINITY;
        for di in -w..=w {
            for dj in -w..=w {
                if let Some(z) = low.get(&(i + di, j + dj)) {
                    g = g.min(*z);
                }
            }
        }
        ground.insert((i, j), g);
    }
    positions.iter().map(|p| p[2] - ground[&cell(p)]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_positions_stay_in_their_voxel() {
        // 0.07 / 0.01 is 7.000000000000001 in f64; near faces f32 rounding crosses them.
        for (x, i) in [(0.07f64, 7i64), (99.99999999, 9999), (-0.0300000001, -4), (123.4500000001, 12345)] {
            let f = f32_in_voxel(x, i, 0.01);
            assert_eq!((f as f64 / 0.01).floor() as i64, i, "{x}");
            assert!((f as f64 - x).abs() < 1e-5);
        }
    }

    #[test]
    fn grvi_of_green_red_and_black() {
        assert_eq!(grvi([0, 100, 0]), 1.0);
        assert_eq!(grvi([100, 0, 0]), -1.0);
        assert_eq!(grvi([0, 0, 255]), 0.0);
        assert!((grvi([50, 150, 0]) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn height_above_a_sloped_ground_with_a_wall_on_it() {
        let mut pts = Vec::new();
        for i in 0..200 {
            for j in 0..40 {
                let (x, y) = (i as f32 * 0.05, j as f32 * 0.05);
                pts.push([x, y, 0.1 * x]);
                // A wall of canopy 1 m above the ground over part of it, no ground seen there.
                if (0.8..1.2).contains(&y) {
                    pts.push([x, y, 0.1 * x + 1.0]);
                }
            }
        }
        let h = height_above_ground(&pts);
        for (p, h) in pts.iter().zip(&h) {
            let want = p[2] - 0.1 * p[0];
            // The window takes the lowest cell around: on a slope that is up to a window lower.
            assert!((h - want).abs() < 0.1 * (GROUND_CELL_M as f32 * (GROUND_WINDOW_CELLS as f32 + 1.0)) + 1e-3, "{p:?} {h} {want}");
        }
    }
}
