//! Distance from a map's points to the simulator's true surfaces (simulated sessions):
//! `cargo run --example map_quality -- MAP_DIR SEED [STEP]` prints mean, p50, p95, max.

use sensorbox::geodesy::EnuFrame;
use sensorbox::geom::Vec3;
use sensorbox::mapping::io::read_map;
use sensorbox::rng::Rng;
use sensorbox::sim::{layout::VineyardLayout, scene::Vineyard};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: map_quality MAP_DIR SEED [STEP]");
        std::process::exit(2);
    }
    let seed: u64 = args[2].parse().expect("seed");
    let step: usize = args.get(3).map(|s| s.parse().expect("step")).unwrap_or(1);
    let root = Rng::new(seed);
    let layout = VineyardLayout::paper_block(&mut root.fork("layout"));
    let scene = Vineyard::new(&layout, &mut root.fork("scene"));
    let sim_w = EnuFrame::new(layout.origin_lat_deg, layout.origin_lon_deg, layout.origin_height_m);
    // map.copc.laz (the default) or map.ply (`map --ply`), in ENU either way.
    let dir = std::path::Path::new(&args[1]);
    let file = ["map.copc.laz", "map.ply"].map(|f| dir.join(f)).into_iter().find(|p| p.is_file()).expect("map.copc.laz or map.ply in MAP_DIR");
    let cloud = read_map(&file).expect("a readable map");
    let map_w = cloud.origin.expect("origin");
    let mut d: Vec<f64> = cloud
        .positions
        .iter()
        .step_by(step)
        .map(|p| {
            let (la, lo, h) = map_w.to_geodetic(Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            scene.distance_to_surface(sim_w.to_enu(la, lo, h))
        })
        .collect();
    d.sort_by(f64::total_cmp);
    let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
    println!("points {} mean {:.4} p50 {:.4} p95 {:.4} max {:.4}", d.len(), d.iter().sum::<f64>() / d.len() as f64, q(0.5), q(0.95), q(1.0));
}
