#include "deploy/perception/channel_map.h"

#include <cmath>
#include <stdexcept>
#include <string>

// GCC 12 reports false "(may be) used uninitialized" warnings inside Eigen's AVX-512 packet code (the
// intrinsics' own `__m512d __Y = __Y;` idiom).
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#pragma GCC diagnostic ignored "-Wuninitialized"
#include <Eigen/Eigenvalues>

namespace wm::deploy {

void ChannelMap::adapter_input(const DescriptorGrid& grid, const std::vector<float>& grid_mask,
                               float* out) const {
  std::vector<float> centred(static_cast<size_t>(dim));
  adapter_input(grid, grid_mask, out, centred.data());
}

void ChannelMap::adapter_input(const DescriptorGrid& grid, const std::vector<float>& grid_mask, float* out,
                               float* centred) const {
  if (grid.dim != dim)
    throw std::invalid_argument("ChannelMap: descriptors have " + std::to_string(grid.dim) +
                                " channels, the map was fitted on " + std::to_string(dim));
  if (grid_mask.size() != size_t(kCells))
    throw std::invalid_argument("ChannelMap: grid mask has " + std::to_string(grid_mask.size()) +
                                " cells, expected 1024");
  // out (33, 32·32): out[k, c] = components[k] · (x_c − mean)
  for (int c = 0; c < kCells; ++c) {
    const float* x = grid.cell(c);
    for (int d = 0; d < dim; ++d) centred[d] = x[d] - mean[size_t(d)];
    for (int k = 0; k < kAdapterChannels; ++k) {
      const float* w = components.data() + size_t(k) * size_t(dim);
      float acc = 0;
      for (int d = 0; d < dim; ++d) acc += w[d] * centred[d];
      out[size_t(k) * kCells + size_t(c)] = acc;
    }
    out[size_t(kAdapterChannels) * kCells + size_t(c)] = grid_mask[size_t(c)];
  }
}

ChannelMap fit_channel_map(const std::vector<float>& x, int64_t n, int dim) {
  if (dim < kAdapterChannels)
    throw std::invalid_argument("fit_channel_map: descriptors of dim " + std::to_string(dim) +
                                " < 32 channels");
  if (n < 2 * kAdapterChannels || x.size() != size_t(n) * size_t(dim))
    throw std::invalid_argument("fit_channel_map: need at least 64 descriptors of dim " +
                                std::to_string(dim) + ", got " + std::to_string(n));
  Eigen::VectorXd mean = Eigen::VectorXd::Zero(dim);
  for (int64_t i = 0; i < n; ++i)
    for (int d = 0; d < dim; ++d) mean[d] += x[size_t(i * dim + d)];
  mean /= double(n);
  Eigen::MatrixXd cov = Eigen::MatrixXd::Zero(dim, dim);
  Eigen::VectorXd row(dim);
  for (int64_t i = 0; i < n; ++i) {
    for (int d = 0; d < dim; ++d) row[d] = x[size_t(i * dim + d)] - mean[d];
    cov.selfadjointView<Eigen::Lower>().rankUpdate(row);
  }
  cov = cov.selfadjointView<Eigen::Lower>();
  cov /= double(n - 1);
  Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(cov);
  if (eig.info() != Eigen::Success) throw std::runtime_error("fit_channel_map: eigendecomposition failed");
  ChannelMap map;
  map.dim = dim;
  map.mean.assign(mean.data(), mean.data() + dim);
  map.components.resize(size_t(kAdapterChannels) * size_t(dim));
  for (int k = 0; k < kAdapterChannels; ++k) {
    Eigen::VectorXd v = eig.eigenvectors().col(dim - 1 - k);  // ascending order → largest first
    Eigen::Index arg;
    v.cwiseAbs().maxCoeff(&arg);
    if (v[arg] < 0) v = -v;
    for (int d = 0; d < dim; ++d) map.components[size_t(k) * size_t(dim) + size_t(d)] = float(v[d]);
    map.variance.push_back(eig.eigenvalues()[dim - 1 - k]);
  }
  return map;
}

}  // namespace wm::deploy
