// GEMM throughput benchmark: prints a Markdown table of median time and GFLOP/s per shape, transpose
// variant and thread count, with Eigen's own GEMM on a couple of shapes as an in-sitting reference.
//
//   bench_gemm [--reps N] [--threads 1,2] [--filter SUBSTRING]
//
// Variants name the storage of A and B (all row-major buffers): N = as is, T = stored transposed, e.g.
// NT is C = A·Bᵀ with B stored (N,K) -- the dX = dY·Wᵀ of a linear layer -- and TN is C = Aᵀ·B with A
// stored (K,M) -- the dW = dYᵀ·X.
#include <omp.h>

// GCC 12 flags the self-initialized _mm512_undefined_ps() placeholder in its AVX-512 headers, reached here
// through Eigen's packing code; the warning is spurious.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

#include <Eigen/Core>
#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include "bench_common.h"
#include "core/gemm.h"

namespace {

struct Options {
  int reps = 50;
  std::vector<int> threads = {1, 2};
  std::string filter;
};

const char* const kUsage =
    "usage: bench_gemm [--reps N] [--threads 1,2] [--filter SUBSTRING]\n"
    "  --reps N          timed repetitions per row after warm-up (median reported; default 50)\n"
    "  --threads LIST    comma-separated OpenMP thread counts (default 1,2)\n"
    "  --filter S        only rows whose label contains S (e.g. 704x256x512, eigen, batched)\n";

template <class T>
std::vector<T> random_vec(int64_t n, uint32_t seed) {
  std::vector<T> v(static_cast<size_t>(n));
  std::mt19937 gen(seed);
  std::uniform_real_distribution<float> dist(-1.0f, 1.0f);
  for (auto& x : v) x = T(dist(gen));
  return v;
}

// Median wall time of `fn` in milliseconds over `reps` runs, after a warm-up.
double median_ms(int reps, const std::function<void()>& fn) {
  for (int i = 0; i < std::max(3, reps / 10); ++i) fn();
  std::vector<double> ms(static_cast<size_t>(reps));
  for (int i = 0; i < reps; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    fn();
    ms[size_t(i)] = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  }
  std::nth_element(ms.begin(), ms.begin() + reps / 2, ms.end());
  return ms[size_t(reps / 2)];
}

void row(const std::string& label, const std::string& variant, int threads, double ms, double flops) {
  std::printf("| %-24s | %-7s | %7d | %9.3f | %8.1f |\n", label.c_str(), variant.c_str(), threads, ms,
              flops / (ms * 1e6));
  std::fflush(stdout);
}

std::string shape(int64_t M, int64_t N, int64_t K) {
  return std::to_string(M) + "x" + std::to_string(N) + "x" + std::to_string(K);
}

// C (M,N) = op(A)·op(B) with row-major storage; variant[0]/[1] say whether A/B are stored transposed.
template <class T>
void bench_gemm(const Options& o, const char* type, int64_t M, int64_t N, int64_t K, const char* variant) {
  const std::string label = std::string(type) + " " + shape(M, N, K);
  if (!o.filter.empty() && (label + " " + variant).find(o.filter) == std::string::npos) return;
  const bool ta = variant[0] == 'T', tb = variant[1] == 'T';
  auto A = random_vec<T>(M * K, 1), B = random_vec<T>(K * N, 2);
  std::vector<T> C(size_t(M * N));
  const int64_t rs_a = ta ? 1 : K, cs_a = ta ? M : 1, rs_b = tb ? 1 : N, cs_b = tb ? K : 1;
  for (int t : o.threads) {
    omp_set_num_threads(t);
    const double ms = median_ms(o.reps, [&] {
      wm::gemm::gemm<T>(M, N, K, 1, A.data(), rs_a, cs_a, B.data(), rs_b, cs_b, 0, C.data(), N, 1);
    });
    row(label, variant, t, ms, 2.0 * double(M) * double(N) * double(K));
  }
}

void bench_batched(const Options& o, int64_t batch, int64_t M, int64_t N, int64_t K, const char* variant) {
  const std::string label = "f32 batched " + std::to_string(batch) + "x" + shape(M, N, K);
  if (!o.filter.empty() && (label + " " + variant).find(o.filter) == std::string::npos) return;
  const bool tb = variant[1] == 'T';
  auto A = random_vec<float>(batch * M * K, 1), B = random_vec<float>(batch * K * N, 2);
  std::vector<float> C(size_t(batch * M * N));
  for (int t : o.threads) {
    omp_set_num_threads(t);
    const double ms = median_ms(o.reps, [&] {
      wm::gemm::sgemm_batched(batch, M, N, K, 1.0f, A.data(), K, 1, M * K, B.data(), tb ? 1 : N, tb ? K : 1,
                              K * N, 0.0f, C.data(), N, 1, M * N);
    });
    row(label, variant, t, ms, 2.0 * double(batch) * double(M) * double(N) * double(K));
  }
}

void bench_eigen(const Options& o, int64_t M, int64_t N, int64_t K) {
  const std::string label = "eigen f32 " + shape(M, N, K);
  if (!o.filter.empty() && label.find(o.filter) == std::string::npos) return;
  using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  RowMat A = RowMat::Random(M, K), B = RowMat::Random(K, N), C(M, N);
  for (int t : o.threads) {
    omp_set_num_threads(t);
    Eigen::setNbThreads(t);
    const double ms = median_ms(o.reps, [&] { C.noalias() = A * B; });
    row(label, "NN", t, ms, 2.0 * double(M) * double(N) * double(K));
  }
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  const int code = wm::bench::Args("bench_gemm", kUsage)
                       .integer("--reps", o.reps, 1)
                       .integers("--threads", o.threads)
                       .text("--filter", o.filter)
                       .parse(argc, argv);
  if (code >= 0) return code;
#ifdef __AVX512F__
  std::printf("kernels: AVX-512, OpenMP max threads %d\n\n", omp_get_max_threads());
#else
  std::printf("kernels: portable (no AVX-512), OpenMP max threads %d\n\n", omp_get_max_threads());
#endif
  std::printf("| %-24s | %-7s | %7s | %9s | %8s |\n", "shape (MxNxK)", "variant", "threads", "median ms",
              "GFLOP/s");
  std::printf("|%s|%s|%s|%s|%s|\n", std::string(26, '-').c_str(), std::string(9, '-').c_str(),
              std::string(9, '-').c_str(), std::string(11, '-').c_str(), std::string(10, '-').c_str());

  // Transformer layer shapes at 64 x 11 tokens: forward (NN), dX (NT) and dW (TN, K = 704 reduction).
  const int64_t layer_shapes[][3] = {{704, 256, 512}, {704, 512, 256}, {704, 256, 256}, {704, 768, 256}};
  bench_gemm<float>(o, "f32", 1024, 1024, 1024, "NN");
  bench_gemm<float>(o, "f32", 1024, 1024, 1024, "NT");
  bench_gemm<float>(o, "f32", 1024, 1024, 1024, "TN");
  for (const auto& s : layer_shapes) {
    for (const char* v : {"NN", "NT", "TN"}) bench_gemm<float>(o, "f32", s[0], s[1], s[2], v);
  }
  // Weight gradients dW (out,in) = dYᵀ (out,704) · X (704,in).
  bench_gemm<float>(o, "f32", 256, 512, 704, "TN");
  bench_gemm<float>(o, "f32", 512, 256, 704, "TN");
  bench_gemm<float>(o, "f32", 256, 256, 704, "TN");
  bench_gemm<float>(o, "f32", 768, 256, 704, "TN");
  // Small and skinny.
  bench_gemm<float>(o, "f32", 64, 256, 256, "NN");
  bench_gemm<float>(o, "f32", 64, 256, 256, "NT");
  bench_batched(o, 512, 11, 11, 32, "NT");
  bench_batched(o, 512, 11, 32, 11, "NN");
  // fp64 and the Eigen reference.
  bench_gemm<double>(o, "f64", 1024, 1024, 1024, "NN");
  bench_gemm<double>(o, "f64", 704, 256, 512, "NN");
  bench_eigen(o, 1024, 1024, 1024);
  bench_eigen(o, 704, 256, 512);
  return 0;
}
