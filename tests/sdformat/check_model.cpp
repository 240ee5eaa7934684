// Parses a Gazebo model folder's model.sdf with libsdformat (Debian libsdformat-dev) and
// checks what sensorbox writes: one static model, one link, a mesh visual and a mesh
// collision. Exit 0 when libsdformat reports no error. Built by tests/mapping.rs.
#include <sdf/sdf.hh>
#include <iostream>

int main(int argc, char **argv) {
  if (argc != 2) {
    std::cerr << "usage: check_model MODEL_DIR/model.sdf\n";
    return 2;
  }
  sdf::Root root;
  sdf::Errors errors = root.Load(argv[1]);
  for (const auto &e : errors) std::cerr << "sdformat error: " << e << "\n";
  if (!errors.empty()) return 1;
  const sdf::Model *model = root.Model();
  if (!model) { std::cerr << "no model\n"; return 1; }
  if (!model->Static()) { std::cerr << "model not static\n"; return 1; }
  if (model->LinkCount() != 1) { std::cerr << "links: " << model->LinkCount() << "\n"; return 1; }
  const sdf::Link *link = model->LinkByIndex(0);
  if (link->VisualCount() != 1 || link->CollisionCount() != 1) { std::cerr << "visual/collision count\n"; return 1; }
  const sdf::Mesh *vis = link->VisualByIndex(0)->Geom()->MeshShape();
  const sdf::Mesh *col = link->CollisionByIndex(0)->Geom()->MeshShape();
  if (!vis || !col) { std::cerr << "geometry is not a mesh\n"; return 1; }
  std::cout << "model " << model->Name() << " visual " << vis->Uri() << " collision " << col->Uri() << "\n";
  return 0;
}
