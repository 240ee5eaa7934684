//! `sensorbox mesh`: a map (COPC, LAS/LAZ or PLY) -> Poisson-disk samples -> normals -> Ball Pivoting -> colour
//! transfer (vertex colours from the dense map, and a baked texture atlas: each triangle
//! gets a square of texels) -> OBJ + MTL + PNG, PLY mesh, and a Gazebo model folder
//! (visual: the textured OBJ; collision: a vertex-clustered, decimated binary STL).

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;
use tracing::info;

use super::io::{read_map, MapIoError};
use crate::formats::png::{encode_png, PngKind};
use crate::formats::{ply, ImageRows};
use super::kdtree::KdTree;
use super::mesh_tiles::{tiled_colours, tiled_mean_spacing, tiled_poisson_disk, tiled_surface, Buckets, Tiling};
use super::MappingError;

type P = [f32; 3];

#[derive(Debug, Clone, Default)]
pub struct MeshOptions {
    /// Poisson-disk radius; default 1.5 x the map's mean spacing.
    pub sample_radius: Option<f64>,
    /// Ball radii; default 1.5, 3 and 6 x the samples' mean spacing.
    pub radii: Vec<f64>,
    pub gazebo: Option<String>,
    /// Tile side, metres (default [`DEFAULT_TILE_M`]).
    pub tile_m: Option<f64>,
}

/// Tiles of 4 m: a few hundred thousand of a map's points each (they stay in cache), and a
/// band of neighbours' points (about 0.3 m at the default radii) that adds about a third to
/// each tile's work.
pub const DEFAULT_TILE_M: f64 = 4.0;

fn progress_bar(tiles: u64) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(tiles);
    if let Ok(style) = indicatif::ProgressStyle::with_template("meshing {bar:30} {pos}/{len} tiles {elapsed}") {
        bar.set_style(style);
    }
    bar
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct MeshReport {
    pub map_points: usize,
    /// Tile side, metres, and the tiles that hold map points.
    pub tile_m: f32,
    pub tiles: usize,
    pub map_spacing_m: f32,
    pub sample_radius_m: f32,
    pub samples: usize,
    pub radii_m: Vec<f32>,
    pub triangles: usize,
    /// Triangles a tile made that the join dropped at a seam (their edge was taken).
    pub seam_dropped: usize,
    pub vertices_used: usize,
    pub area_m2: f64,
    pub collision_triangles: usize,
    pub outputs: Vec<String>,
}

/// A triangle mesh with per-vertex colours and normals.
#[derive(Debug, Clone, Default)]
pub struct Mesh {
    pub vertices: Vec<P>,
    pub normals: Vec<P>,
    pub colours: Vec<[u8; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

fn ioerr(path: &Path) -> impl Fn(std::io::Error) -> MappingError + '_ {
    move |source| MappingError::Io(MapIoError::Io { path: path.to_path_buf(), source })
}

/// Sensor positions `sensorbox map` wrote beside the map (`map_path.csv`: t_ns,x,y,z), if any.
fn sensor_path(map: &Path) -> Vec<P> {
    let Ok(text) = std::fs::read_to_string(map.with_file_name("map_path.csv")) else { return Vec::new() };
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let v: Vec<f32> = l.split(',').skip(1).filter_map(|x| x.trim().parse().ok()).collect();
            (v.len() == 3).then(|| [v[0], v[1], v[2]])
        })
        .collect()
}

/// Builds the mesh of a map, tile by tile (`mesh_tiles`: tiles in parallel, one progress tick
/// a tile).
pub fn mesh_map(map: &Path, opts: &MeshOptions) -> Result<(Mesh, MeshReport), MappingError> {
    let cloud = read_map(map)?;
    if cloud.positions.len() < 3 {
        return Err(MappingError::Io(MapIoError::Ply { path: map.into(), reason: format!("{} points: too few to mesh", cloud.positions.len()) }));
    }
    let tile_m = opts.tile_m.unwrap_or(DEFAULT_TILE_M) as f32;
    if !(tile_m.is_finite() && tile_m > 0.0) {
        return Err(MappingError::Mesh(format!("tile size {tile_m} m: must be positive")));
    }
    let mut report = MeshReport { map_points: cloud.positions.len(), tile_m, ..Default::default() };
    let tiling = Tiling::new(&cloud.positions, tile_m).map_err(|e| MappingError::Mesh(format!("{}: {e}", map.display())))?;
    let dense = Buckets::new(&tiling, &cloud.positions);
    report.tiles = (0..tiling.len()).filter(|&t| !dense.of(t).is_empty()).count();
    // A map's points are a voxel apart (1 cm by default): a 5 cm band finds every neighbour.
    let spacing = tiled_mean_spacing(&tiling, &dense, &cloud.positions, 0.05);
    report.map_spacing_m = spacing;
    let radius = opts.sample_radius.map(|r| r as f32).unwrap_or(1.5 * spacing);
    if !(radius.is_finite() && radius > 0.0) {
        return Err(MappingError::Mesh(format!("sample radius {radius} m: must be positive")));
    }
    report.sample_radius_m = radius;
    let (keep, samples) = tiled_poisson_disk(&tiling, &dense, &cloud.positions, radius);
    let vertices: Vec<P> = keep.iter().map(|&i| cloud.positions[i as usize]).collect();
    report.samples = vertices.len();
    info!(map_points = report.map_points, spacing_m = spacing, samples = vertices.len(), tiles = report.tiles, "Poisson-disk samples");
    let s_spacing = tiled_mean_spacing(&tiling, &samples, &vertices, 4.0 * radius);
    let radii: Vec<f32> = if opts.radii.is_empty() { vec![1.5 * s_spacing, 3.0 * s_spacing, 6.0 * s_spacing] } else { opts.radii.iter().map(|&r| r as f32).collect() };
    if radii.iter().any(|r| !(r.is_finite() && *r > 0.0)) {
        return Err(MappingError::Mesh(format!("ball radii {radii:?}: must be positive")));
    }
    let mut radii = radii;
    radii.sort_by(f32::total_cmp);
    report.radii_m = radii.clone();
    let path = sensor_path(map);
    let path_tree = KdTree::new(&path);
    let towards = |p: &P| {
        // Towards the nearest position the sensor box had, or up without a path.
        let mut out = Vec::with_capacity(1);
        path_tree.knn(p, 1, &mut out);
        match out.first() {
            Some(&(_, i)) => path[i as usize],
            None => [p[0], p[1], p[2] + 10.0],
        }
    };
    let bar = progress_bar(tiling.len() as u64);
    let surface = tiled_surface(&tiling, &vertices, &samples, &radii, s_spacing, towards, || bar.inc(1));
    bar.finish_and_clear();
    let (nrm, triangles) = (surface.normals, surface.triangles);
    report.triangles = triangles.len();
    report.seam_dropped = surface.seam_dropped;
    let mut used = vec![false; vertices.len()];
    for t in &triangles {
        for &v in t {
            used[v as usize] = true;
        }
    }
    report.vertices_used = used.iter().filter(|u| **u).count();
    report.area_m2 = triangles.iter().map(|t| tri_area(&vertices, t) as f64).sum();
    info!(triangles = triangles.len(), area_m2 = report.area_m2, "Ball Pivoting");
    // Colour transfer: each vertex takes the mean colour of the dense map's points around it
    // (its 6 nearest), so the sparser mesh keeps the map's colours.
    let colours = match &cloud.rgb {
        Some(rgb) => tiled_colours(&tiling, &dense, &cloud.positions, rgb, &vertices, &samples, radius),
        None => vec![[180, 180, 180]; vertices.len()],
    };
    Ok((Mesh { vertices, normals: nrm, colours, triangles }, report))
}

fn tri_area(v: &[P], t: &[u32; 3]) -> f32 {
    let (a, b, c) = (v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]);
    let (u, w) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
    let n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
    0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
}

/// Texels per atlas cell side (one triangle a cell, in its lower half).
const CELL: u32 = 4;

/// Writes `<name>.obj`, `<name>.mtl`, `<name>.png` (the baked atlas) and `<name>.ply`
/// (vertex colours) into `dir`. Returns the file names.
pub fn write_mesh_files(dir: &Path, name: &str, mesh: &Mesh) -> Result<Vec<String>, MappingError> {
    std::fs::create_dir_all(dir).map_err(ioerr(dir))?;
    let cells_needed = mesh.triangles.len().max(1);
    let per_row = (cells_needed as f64).sqrt().ceil() as u32;
    let side = per_row * CELL;
    let mut tex = vec![0u8; (side * side * 3) as usize];
    let mut uvs: Vec<[f32; 2]> = Vec::with_capacity(mesh.triangles.len() * 3);
    for (t_i, t) in mesh.triangles.iter().enumerate() {
        let cell = t_i as u32;
        let (cx, cy) = ((cell % per_row) * CELL, (cell / per_row) * CELL);
        // Corners of the lower half of the cell, at texel centres, so sampling stays inside.
        let (lo, hi) = (0.5f32, CELL as f32 - 0.5);
        let corners: [[f32; 2]; 3] = [[lo, lo], [hi, lo], [lo, hi]];
        let cols = t.map(|v| mesh.colours[v as usize]);
        // Bake: each texel takes the barycentric blend of the vertex colours (the texels of
        // the upper half, unused, the nearest blend, so filtering never bleeds black in).
        for y in 0..CELL {
            for x in 0..CELL {
                let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
                let w = barycentric(corners, [fx, fy]);
                let k = (((cy + y) * side + cx + x) * 3) as usize;
                for ch in 0..3 {
                    tex[k + ch] = (w[0] * cols[0][ch] as f32 + w[1] * cols[1][ch] as f32 + w[2] * cols[2][ch] as f32).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        for c in corners {
            // OBJ v runs upwards, image rows downwards.
            uvs.push([(cx as f32 + c[0]) / side as f32, 1.0 - (cy as f32 + c[1]) / side as f32]);
        }
    }
    let png_name = format!("{name}.png");
    write_png(&dir.join(&png_name), side, side, &tex)?;
    let mtl_name = format!("{name}.mtl");
    let mtl = dir.join(&mtl_name);
    std::fs::write(&mtl, format!("# sensorbox mesh\nnewmtl map\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {png_name}\n")).map_err(ioerr(&mtl))?;
    let obj_name = format!("{name}.obj");
    let obj = dir.join(&obj_name);
    {
        let mut w = BufWriter::new(std::fs::File::create(&obj).map_err(ioerr(&obj))?);
        let e = ioerr(&obj);
        writeln!(w, "# sensorbox mesh: metres, East-North-Up\nmtllib {mtl_name}\no map").map_err(&e)?;
        for v in &mesh.vertices {
            writeln!(w, "v {} {} {}", v[0], v[1], v[2]).map_err(&e)?;
        }
        for n in &mesh.normals {
            writeln!(w, "vn {} {} {}", n[0], n[1], n[2]).map_err(&e)?;
        }
        for uv in &uvs {
            writeln!(w, "vt {} {}", uv[0], uv[1]).map_err(&e)?;
        }
        writeln!(w, "usemtl map").map_err(&e)?;
        for (i, t) in mesh.triangles.iter().enumerate() {
            let (a, b, c) = (t[0] + 1, t[1] + 1, t[2] + 1);
            let u = 3 * i as u32 + 1;
            writeln!(w, "f {a}/{u}/{a} {b}/{}/{b} {c}/{}/{c}", u + 1, u + 2).map_err(&e)?;
        }
        w.flush().map_err(&e)?;
    }
    let ply_name = format!("{name}.ply");
    write_mesh_ply(&dir.join(&ply_name), mesh)?;
    Ok(vec![obj_name, mtl_name, png_name, ply_name])
}

fn barycentric(c: [[f32; 2]; 3], p: [f32; 2]) -> [f32; 3] {
    let d = (c[1][1] - c[2][1]) * (c[0][0] - c[2][0]) + (c[2][0] - c[1][0]) * (c[0][1] - c[2][1]);
    let a = ((c[1][1] - c[2][1]) * (p[0] - c[2][0]) + (c[2][0] - c[1][0]) * (p[1] - c[2][1])) / d;
    let b = ((c[2][1] - c[0][1]) * (p[0] - c[2][0]) + (c[0][0] - c[2][0]) * (p[1] - c[2][1])) / d;
    let a = a.clamp(0.0, 1.0);
    let b = b.clamp(0.0, 1.0 - a);
    [a, b, 1.0 - a - b]
}

fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<(), MappingError> {
    let png = encode_png(ImageRows::packed(w, h, 3, rgb), PngKind::Rgb8).map_err(|e| MappingError::Io(MapIoError::Io { path: path.into(), source: std::io::Error::other(e) }))?;
    std::fs::write(path, png).map_err(ioerr(path))
}

/// Binary PLY mesh: vertices with normals and colours, faces.
pub fn write_mesh_ply(path: &Path, mesh: &Mesh) -> Result<(), MappingError> {
    let mut w = BufWriter::new(std::fs::File::create(path).map_err(ioerr(path))?);
    let e = ioerr(path);
    let header = ply::header(
        &["sensorbox mesh: metres, East-North-Up".into()],
        &[
            ply::Element { name: "vertex", count: mesh.vertices.len() as u64, properties: &["float x", "float y", "float z", "float nx", "float ny", "float nz", "uchar red", "uchar green", "uchar blue"] },
            ply::Element { name: "face", count: mesh.triangles.len() as u64, properties: &["list uchar int vertex_indices"] },
        ],
    );
    w.write_all(header.as_bytes()).map_err(&e)?;
    for i in 0..mesh.vertices.len() {
        for v in mesh.vertices[i].iter().chain(mesh.normals[i].iter()) {
            w.write_all(&v.to_le_bytes()).map_err(&e)?;
        }
        w.write_all(&mesh.colours[i]).map_err(&e)?;
    }
    for t in &mesh.triangles {
        w.write_all(&[3]).map_err(&e)?;
        for v in t {
            w.write_all(&(*v as i32).to_le_bytes()).map_err(&e)?;
        }
    }
    w.flush().map_err(&e)
}

/// Vertex clustering: vertices merged per cube of `cell` metres (their mean), triangles whose
/// corners fall in fewer than three cubes dropped. Coarse, watertight enough for collisions.
pub fn decimate(mesh: &Mesh, cell: f32) -> (Vec<P>, Vec<[u32; 3]>) {
    use std::collections::HashMap;
    let mut ids: HashMap<(i32, i32, i32), u32> = HashMap::new();
    let mut sums: Vec<([f64; 3], u32)> = Vec::new();
    let map: Vec<u32> = mesh
        .vertices
        .iter()
        .map(|v| {
            let k = ((v[0] / cell).floor() as i32, (v[1] / cell).floor() as i32, (v[2] / cell).floor() as i32);
            let id = *ids.entry(k).or_insert_with(|| {
                sums.push(([0.0; 3], 0));
                (sums.len() - 1) as u32
            });
            let s = &mut sums[id as usize];
            for (sa, va) in s.0.iter_mut().zip(v) {
                *sa += *va as f64;
            }
            s.1 += 1;
            id
        })
        .collect();
    let verts: Vec<P> = sums.iter().map(|(s, n)| s.map(|c| (c / *n as f64) as f32)).collect();
    let mut seen = std::collections::HashSet::new();
    let mut tris = Vec::new();
    for t in &mesh.triangles {
        let m = t.map(|v| map[v as usize]);
        if m[0] == m[1] || m[1] == m[2] || m[0] == m[2] {
            continue;
        }
        let mut key = m;
        key.sort_unstable();
        if seen.insert(key) {
            tris.push(m);
        }
    }
    (verts, tris)
}

/// Binary STL.
pub fn write_stl(path: &Path, verts: &[P], tris: &[[u32; 3]]) -> Result<(), MappingError> {
    let mut w = BufWriter::new(std::fs::File::create(path).map_err(ioerr(path))?);
    let e = ioerr(path);
    let mut header = [0u8; 80];
    header[..26].copy_from_slice(b"sensorbox collision mesh  ");
    w.write_all(&header).map_err(&e)?;
    w.write_all(&(tris.len() as u32).to_le_bytes()).map_err(&e)?;
    for t in tris {
        let (a, b, c) = (verts[t[0] as usize], verts[t[1] as usize], verts[t[2] as usize]);
        let (u, v) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-20);
        for x in n.map(|c| c / l).iter().chain(&a).chain(&b).chain(&c) {
            w.write_all(&x.to_le_bytes()).map_err(&e)?;
        }
        w.write_all(&[0, 0]).map_err(&e)?;
    }
    w.flush().map_err(&e)
}

/// Checks a Gazebo model name: it becomes a folder and a `model://` URI.
fn valid_model_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 64 && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// Writes the Gazebo model folder `<out>/<name>/`: model.config, model.sdf (static, visual =
/// the textured OBJ, collision = decimated STL), meshes/. Returns the folder.
pub fn write_gazebo_model(out: &Path, name: &str, mesh: &Mesh, collision_cell_m: f32) -> Result<(PathBuf, usize), MappingError> {
    if !valid_model_name(name) {
        return Err(MappingError::Mesh(format!("--gazebo {name:?}: use letters, digits, '_' and '-' (it names a folder and a model:// URI)")));
    }
    let dir = out.join(name);
    let meshes = dir.join("meshes");
    write_mesh_files(&meshes, name, mesh)?;
    let (cv, ct) = decimate(mesh, collision_cell_m);
    write_stl(&meshes.join("collision.stl"), &cv, &ct)?;
    let config = format!(
        "<?xml version=\"1.0\"?>\n<model>\n  <name>{name}</name>\n  <version>1.0</version>\n  <sdf version=\"1.7\">model.sdf</sdf>\n  <author>\n    <name>sensorbox</name>\n    <email>none@example.invalid</email>\n  </author>\n  <description>RGB-D reconstruction of a vineyard (sensorbox map + mesh), metres, East-North-Up</description>\n</model>\n"
    );
    std::fs::write(dir.join("model.config"), config).map_err(ioerr(&dir))?;
    let sdf = format!(
        "<?xml version=\"1.0\"?>\n<sdf version=\"1.7\">\n  <model name=\"{name}\">\n    <static>true</static>\n    <link name=\"link\">\n      <visual name=\"visual\">\n        <geometry>\n          <mesh>\n            <uri>model://{name}/meshes/{name}.obj</uri>\n          </mesh>\n        </geometry>\n      </visual>\n      <collision name=\"collision\">\n        <geometry>\n          <mesh>\n            <uri>model://{name}/meshes/collision.stl</uri>\n          </mesh>\n        </geometry>\n      </collision>\n    </link>\n  </model>\n</sdf>\n"
    );
    std::fs::write(dir.join("model.sdf"), sdf).map_err(ioerr(&dir))?;
    Ok((dir, ct.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Mesh {
        Mesh {
            vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
            normals: vec![[0.0, 0.0, 1.0]; 4],
            colours: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn texture_atlas_holds_the_vertex_colours_at_the_uvs() {
        let dir = tempfile::tempdir().unwrap();
        let files = write_mesh_files(dir.path(), "sq", &square()).unwrap();
        assert_eq!(files.len(), 4);
        let obj = std::fs::read_to_string(dir.path().join("sq.obj")).unwrap();
        assert_eq!(obj.lines().filter(|l| l.starts_with("f ")).count(), 2);
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(dir.path().join("sq.png")).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        // Texel under the first vertex's UV of the first triangle: red.
        let vt: Vec<[f32; 2]> = obj.lines().filter_map(|l| l.strip_prefix("vt ")).map(|l| {
            let v: Vec<f32> = l.split(' ').map(|x| x.parse().unwrap()).collect();
            [v[0], v[1]]
        }).collect();
        let px = |uv: [f32; 2]| {
            let (x, y) = ((uv[0] * info.width as f32) as usize, ((1.0 - uv[1]) * info.height as f32) as usize);
            let k = (y * info.width as usize + x) * 3;
            [buf[k], buf[k + 1], buf[k + 2]]
        };
        assert!(px(vt[0])[0] > 200, "{:?}", px(vt[0]));
        assert!(px(vt[1])[1] > 200, "{:?}", px(vt[1]));
    }

    #[test]
    fn decimation_merges_vertices_and_drops_degenerate_triangles() {
        let (v, t) = decimate(&square(), 10.0);
        assert_eq!((v.len(), t.len()), (1, 0));
        let (v, t) = decimate(&square(), 0.5);
        assert_eq!((v.len(), t.len()), (4, 2));
        assert!(!valid_model_name("a/b") && valid_model_name("vineyard_row-2"));
    }
}
