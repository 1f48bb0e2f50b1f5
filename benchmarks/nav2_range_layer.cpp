// Nav2's RangeSensorLayer update loop (nav2_costmap_2d/plugins/range_sensor_layer.cpp) for
// variable rangers with the default parameters (inflate_cone 1, no clearing on max readings,
// track_unknown_space), as benchmarks/bench_update.py times it against the Nav2-exact JAX mode.
// Transcribed statement by statement from jaxfusion/reference/nav2_numpy.py (the plain-Python
// port of the C++): processVariableRangeMsg -> updateCostmap -> update_cell, then
// LayeredCostmap::updateMap -> resetMap + updateCosts, once per reading. No ROS: Costmap2D's
// coordinate helpers and tf2's yaw-only transform are written out.
//
//   g++ -O2 -o nav2_range_layer nav2_range_layer.cpp
//   ./nav2_range_layer readings.f64 H W origin_x origin_y resolution phi_v repeats out.u8
//
// readings.f64: N rows of 7 doubles (x, y, yaw, range, min_range, max_range, field_of_view).
// Prints "readings_per_s" and each of `repeats` runs' rate; writes prob then master
// (H * W bytes each) to out.u8.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <vector>

struct Layer {
  int sx, sy;
  double ox, oy, res, phi_v, max_angle = 0;
  std::vector<unsigned char> prob, master;
  bool world_to_map(double wx, double wy, int& mx, int& my) const {
    if (wx < ox || wy < oy) return false;
    mx = (int)((wx - ox) / res);
    my = (int)((wy - oy) / res);
    return mx < sx && my < sy;
  }
  void no_bounds(double wx, double wy, int& mx, int& my) const {
    mx = (int)((wx - ox) / res);
    my = (int)((wy - oy) / res);
  }
  void enforce(double wx, double wy, int& mx, int& my) const {
    if (wx < ox) mx = 0; else if (wx > res * sx + ox) mx = sx - 1; else mx = (int)((wx - ox) / res);
    if (wy < oy) my = 0; else if (wy > res * sy + oy) my = sy - 1; else my = (int)((wy - oy) / res);
  }
  static double normalize_angle(double a) {
    double r = std::fmod(a + M_PI, 2.0 * M_PI);
    return r <= 0.0 ? r + M_PI : r - M_PI;
  }
  double gamma(double theta) const {
    if (std::fabs(theta) > max_angle) return 0.0;
    double q = theta / max_angle;
    return 1.0 - q * q;
  }
  double delta(double phi) const { return 1.0 - (1.0 + std::tanh(2.0 * (phi - phi_v))) / 2.0; }
  double sensor_model(double r, double phi, double theta) const {
    double lbda = delta(phi) * gamma(theta);
    double d = res;
    if (phi >= 0.0 && phi < r - 2.0 * d * r) return (1.0 - lbda) * 0.5;
    if (phi < r - d * r) {
      double q = (phi - (r - 2.0 * d * r)) / (d * r);
      return lbda * 0.5 * (q * q) + (1.0 - lbda) * 0.5;
    }
    if (phi < r + d * r) {
      double j = (r - phi) / (d * r);
      return lbda * ((1.0 - 0.5 * (j * j)) - 0.5) + 0.5;
    }
    return 0.5;
  }
  void update_cell(double o_x, double o_y, double ot, double r, double nx, double ny) {
    int x, y;
    if (!world_to_map(nx, ny, x, y)) return;
    double dx = nx - o_x, dy = ny - o_y;
    double theta = normalize_angle(std::atan2(dy, dx) - ot);
    double phi = std::sqrt(dx * dx + dy * dy);
    double sensor = sensor_model(r, phi, theta);
    double prior = prob[y * sx + x] / 254.0;
    double prob_occ = sensor * prior;
    double prob_not = (1.0 - sensor) * (1.0 - prior);
    prob[y * sx + x] = (unsigned char)((prob_occ / (prob_occ + prob_not)) * 254.0);
  }
  void process(const double* m) {
    double b[4] = {1.7976931348623157e308, 1.7976931348623157e308, -1.7976931348623157e308,
                   -1.7976931348623157e308};
    auto touch = [&](double wx, double wy) {
      b[0] = std::min(wx, b[0]); b[1] = std::min(wy, b[1]);
      b[2] = std::max(wx, b[2]); b[3] = std::max(wy, b[3]);
    };
    float r32 = (float)m[3], rmin = (float)m[4], rmax = (float)m[5], fov = (float)m[6];
    if (!(r32 < rmin || r32 > rmax)) {  // processVariableRangeMsg -> updateCostmap
      max_angle = fov / 2.0f;
      double r = r32;
      double yaw = m[2], qz = std::sin(yaw * 0.5), qw = std::cos(yaw * 0.5);
      double s = 2.0 / (qz * qz + qw * qw), zs = qz * s;
      double m00 = 1.0 - qz * zs, m10 = qw * zs;
      double ox_ = m00 * 0.0 + m[0], oy_ = m10 * 0.0 + m[1];
      double tx = m00 * r + m[0], ty = m10 * r + m[1];
      double dx = tx - ox_, dy = ty - oy_;
      double theta = std::atan2(dy, dx), d = std::sqrt(dx * dx + dy * dy);
      int bx0, by0, bx1, by1, Ox, Oy, ax, ay, bx, by, tcx, tcy;
      no_bounds(ox_, oy_, Ox, Oy);
      bx0 = bx1 = Ox; by0 = by1 = Oy;
      touch(ox_, oy_);
      if (world_to_map(tx, ty, tcx, tcy)) { prob[tcy * sx + tcx] = 233; touch(tx, ty); }
      double mx = ox_ + std::cos(theta - max_angle) * d * 1.2, my = oy_ + std::sin(theta - max_angle) * d * 1.2;
      no_bounds(mx, my, ax, ay);
      bx0 = std::min(bx0, ax); bx1 = std::max(bx1, ax); by0 = std::min(by0, ay); by1 = std::max(by1, ay);
      touch(mx, my);
      mx = ox_ + std::cos(theta + max_angle) * d * 1.2; my = oy_ + std::sin(theta + max_angle) * d * 1.2;
      no_bounds(mx, my, bx, by);
      bx0 = std::min(bx0, bx); bx1 = std::max(bx1, bx); by0 = std::min(by0, by); by1 = std::max(by1, by);
      touch(mx, my);
      bx0 = std::max(0, bx0); by0 = std::max(0, by0);
      bx1 = std::min(sx, bx1); by1 = std::min(sy, by1);
      if (bx1 >= 0 && by1 >= 0)
        for (int cx = bx0; cx <= bx1; ++cx)
          for (int cy = by0; cy <= by1; ++cy)
            update_cell(ox_, oy_, theta, r, ox + (cx + 0.5) * res, oy + (cy + 0.5) * res);
    }
    // LayeredCostmap::updateMap: resetMap + updateCosts over the touched bounds
    int x0, y0, xn, yn;
    enforce(b[0], b[1], x0, y0);
    enforce(b[2], b[3], xn, yn);
    x0 = std::max(0, x0); y0 = std::max(0, y0);
    xn = std::min(sx, xn + 1); yn = std::min(sy, yn + 1);
    if (xn < x0 || yn < y0) return;
    const int clear = (int)(0.2 * 254.0), mark = (int)(0.8 * 254.0);
    for (int j = y0; j < yn; ++j)
      for (int i = x0; i < xn; ++i) {
        unsigned char& out = master[j * sx + i];
        out = 255;
        int p = prob[j * sx + i];
        if (p == 255) continue;
        int current;
        if (p > mark) current = 254; else if (p < clear) current = 0; else continue;
        if (out == 255 || out < current) out = (unsigned char)current;
      }
  }
};

int main(int argc, char** argv) {
  if (argc != 10) { std::fprintf(stderr, "usage: see the header\n"); return 2; }
  FILE* f = std::fopen(argv[1], "rb");
  if (!f) { std::perror(argv[1]); return 1; }
  std::vector<double> rd;
  double row[7];
  while (std::fread(row, sizeof(double), 7, f) == 7) rd.insert(rd.end(), row, row + 7);
  std::fclose(f);
  size_t n = rd.size() / 7;
  int H = std::atoi(argv[2]), W = std::atoi(argv[3]), repeats = std::atoi(argv[8]);
  std::vector<double> rates;
  Layer L;
  for (int k = 0; k < repeats; ++k) {
    L = Layer{W, H, std::atof(argv[4]), std::atof(argv[5]), std::atof(argv[6]), std::atof(argv[7])};
    L.prob.assign((size_t)H * W, 127);
    L.master.assign((size_t)H * W, 255);
    auto t0 = std::chrono::steady_clock::now();
    for (size_t i = 0; i < n; ++i) L.process(&rd[7 * i]);
    double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    rates.push_back(n / dt);
  }
  FILE* o = std::fopen(argv[9], "wb");
  std::fwrite(L.prob.data(), 1, L.prob.size(), o);
  std::fwrite(L.master.data(), 1, L.master.size(), o);
  std::fclose(o);
  std::printf("readings_per_s");
  for (double v : rates) std::printf(" %.1f", v);
  std::printf("\n");
  return 0;
}
