// Tests for core/gemm: fp32/fp64 GEMM against a naive double-precision reference over many shapes,
// layouts (all transpose combinations, column-major C, non-unit and negative strides), alpha/beta
// variants, K == 0, batched products, nested OpenMP use, and bitwise determinism.
#include "core/gemm.h"

#include <gtest/gtest.h>
#include <omp.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <random>
#include <string>
#include <vector>

namespace {

using wm::gemm::dgemm;
using wm::gemm::dgemm_batched;
using wm::gemm::sgemm;
using wm::gemm::sgemm_batched;

// How a (rows, cols) matrix is laid out in memory.
enum class Layout { kRowMajor, kColMajor, kStrided, kReversed };

const char* name(Layout l) {
  switch (l) {
    case Layout::kRowMajor:
      return "row";
    case Layout::kColMajor:
      return "col";
    case Layout::kStrided:
      return "strided";
    case Layout::kReversed:
      return "reversed";
  }
  return "?";
}

// A strided matrix view over its own storage. kStrided uses non-unit strides in both directions (with
// padding between rows); kReversed walks a row-major buffer backwards (negative strides).
template <class T>
struct Mat {
  int64_t rows = 0, cols = 0, rs = 0, cs = 0, offset = 0;
  std::vector<T> storage;

  Mat(int64_t r, int64_t c, Layout layout, T fill = T(0)) : rows(r), cols(c) {
    int64_t size = 0;
    switch (layout) {
      case Layout::kRowMajor:
        rs = c, cs = 1, size = r * c;
        break;
      case Layout::kColMajor:
        rs = 1, cs = r, size = r * c;
        break;
      case Layout::kStrided:
        cs = 2, rs = 2 * c + 3, size = r * rs;
        break;
      case Layout::kReversed:
        rs = -c, cs = -1, size = r * c;
        offset = size - 1;
        break;
    }
    storage.assign(size_t(std::max<int64_t>(size, 1)), fill);
  }
  T* data() { return storage.data() + offset; }
  const T* data() const { return storage.data() + offset; }
  T& operator()(int64_t i, int64_t j) { return data()[i * rs + j * cs]; }
  const T& operator()(int64_t i, int64_t j) const { return data()[i * rs + j * cs]; }
};

template <class T>
void fill_random(Mat<T>& m, uint32_t seed) {
  std::mt19937 gen(seed);
  std::uniform_real_distribution<double> dist(-1.0, 1.0);
  for (int64_t i = 0; i < m.rows; ++i) {
    for (int64_t j = 0; j < m.cols; ++j) m(i, j) = T(dist(gen));
  }
}

// Naive reference C = alpha * A·B + beta * C0 in double, plus the magnitude bound
// |alpha| * sum_k |A(i,k) B(k,j)| + |beta C0(i,j)| used to scale the tolerance.
template <class T>
void reference(const Mat<T>& A, const Mat<T>& B, const Mat<T>& C0, double alpha, double beta,
               std::vector<double>& ref, std::vector<double>& mag) {
  const int64_t M = A.rows, K = A.cols, N = B.cols;
  ref.assign(size_t(M * N), 0.0);
  mag.assign(size_t(M * N), 0.0);
  for (int64_t i = 0; i < M; ++i) {
    for (int64_t j = 0; j < N; ++j) {
      double s = 0, m = 0;
      for (int64_t k = 0; k < K; ++k) {
        const double p = double(A(i, k)) * double(B(k, j));
        s += p;
        m += std::fabs(p);
      }
      double r = alpha * s, g = std::fabs(alpha) * m;
      if (beta != 0) {
        r += beta * double(C0(i, j));
        g += std::fabs(beta * double(C0(i, j)));
      }
      ref[size_t(i * N + j)] = r;
      mag[size_t(i * N + j)] = g;
    }
  }
}

template <class T>
void call_gemm(const Mat<T>& A, const Mat<T>& B, Mat<T>& C, T alpha, T beta) {
  wm::gemm::gemm<T>(A.rows, B.cols, A.cols, alpha, A.data(), A.rs, A.cs, B.data(), B.rs, B.cs, beta, C.data(),
                    C.rs, C.cs);
}

// Error allowed for an element whose terms have magnitude `mag`: a few ulps grown like sqrt(K)
// (random-walk rounding), plus a tiny absolute floor for results that cancel to ~0.
template <class T>
double tolerance(int64_t K, double mag) {
  const double eps = std::numeric_limits<T>::epsilon();
  return 2.0 * eps * std::sqrt(double(K) + 1.0) * mag + 1e-30;
}

struct Case {
  int64_t M, N, K;
  Layout la, lb, lc;
  double alpha, beta;
};

std::string describe(const Case& c) {
  return "M=" + std::to_string(c.M) + " N=" + std::to_string(c.N) + " K=" + std::to_string(c.K) +
         " A=" + name(c.la) + " B=" + name(c.lb) + " C=" + name(c.lc) + " alpha=" + std::to_string(c.alpha) +
         " beta=" + std::to_string(c.beta);
}

// Runs one case and checks every element; beta == 0 cases start from a NaN-filled C.
template <class T>
void check_case(const Case& c, uint32_t seed = 1) {
  SCOPED_TRACE(describe(c));
  Mat<T> A(c.M, c.K, c.la), B(c.K, c.N, c.lb);
  fill_random(A, seed);
  fill_random(B, seed + 1);
  Mat<T> C(c.M, c.N, c.lc, c.beta == 0 ? std::numeric_limits<T>::quiet_NaN() : T(0));
  if (c.beta != 0) fill_random(C, seed + 2);
  std::vector<double> ref, mag;
  reference(A, B, C, c.alpha, c.beta, ref, mag);
  call_gemm(A, B, C, T(c.alpha), T(c.beta));
  int64_t bad = 0;
  for (int64_t i = 0; i < c.M; ++i) {
    for (int64_t j = 0; j < c.N; ++j) {
      const double got = double(C(i, j)), want = ref[size_t(i * c.N + j)];
      const double tol = tolerance<T>(c.K, mag[size_t(i * c.N + j)]);
      if (!(std::fabs(got - want) <= tol)) {
        if (++bad <= 5) ADD_FAILURE() << "C(" << i << "," << j << ") = " << got << ", want " << want;
      }
    }
  }
  EXPECT_EQ(bad, 0);
}

const Layout kAB[] = {Layout::kRowMajor, Layout::kColMajor};

// ---------------------------------------------------------------------------------------------------------

TEST(Sgemm, EdgeShapesAllTransposes) {
  const int64_t sizes[] = {1, 7, 13, 15, 17, 31, 33, 47, 63, 65, 100};
  for (int64_t M : sizes) {
    for (int64_t N : sizes) {
      for (int64_t K : {int64_t(1), int64_t(17), int64_t(65)}) {
        for (Layout la : kAB) {
          for (Layout lb : kAB) check_case<float>({M, N, K, la, lb, Layout::kRowMajor, 1.0, 0.0});
        }
      }
    }
  }
}

TEST(Sgemm, EdgeReductionLengths) {
  // K around the 16-wide packing transposes and the KC block boundaries (384, balanced splits).
  for (int64_t K : {2, 15, 16, 31, 33, 255, 257, 383, 385, 700, 769}) {
    for (Layout la : kAB) {
      for (Layout lb : kAB) check_case<float>({29, 45, K, la, lb, Layout::kRowMajor, 1.0, 0.0});
    }
  }
}

TEST(Sgemm, TransformerShapesAllTransposes) {
  const int64_t shapes[][3] = {{704, 256, 512}, {704, 512, 256}, {256, 512, 704}, {64, 256, 256}};
  for (const auto& s : shapes) {
    for (Layout la : kAB) {
      for (Layout lb : kAB) check_case<float>({s[0], s[1], s[2], la, lb, Layout::kRowMajor, 1.0, 0.0});
    }
  }
}

TEST(Sgemm, MultipleCacheBlocks) {
  // Crosses the MC (252), KC (384) and NC (4096) block sizes at once.
  check_case<float>({600, 33, 1000, Layout::kRowMajor, Layout::kRowMajor, Layout::kRowMajor, 1.0, 0.5});
  check_case<float>({30, 4200, 800, Layout::kRowMajor, Layout::kColMajor, Layout::kRowMajor, 1.0, 0.0});
  check_case<float>({517, 300, 900, Layout::kColMajor, Layout::kColMajor, Layout::kRowMajor, -1.0, 1.0});
}

TEST(Sgemm, AlphaBeta) {
  const double ab[][2] = {{1, 0}, {2.5, 0}, {1, 1}, {-0.5, 0.75}, {0, 2}, {0, 0}, {1.5, -1}};
  for (const auto& v : ab) {
    for (Layout la : kAB) {
      for (Layout lb : kAB) {
        check_case<float>({47, 65, 33, la, lb, Layout::kRowMajor, v[0], v[1]});
        check_case<float>({100, 64, 300, la, lb, Layout::kColMajor, v[0], v[1]});
      }
    }
  }
}

TEST(Sgemm, BetaZeroIgnoresNaN) {
  Mat<float> A(20, 30, Layout::kRowMajor), B(30, 40, Layout::kRowMajor);
  fill_random(A, 3);
  fill_random(B, 4);
  Mat<float> C(20, 40, Layout::kRowMajor, std::numeric_limits<float>::quiet_NaN());
  call_gemm(A, B, C, 1.0f, 0.0f);
  for (float v : C.storage) EXPECT_FALSE(std::isnan(v));
  // alpha == 0 and beta == 0 writes zeros over NaN as well.
  Mat<float> Z(20, 40, Layout::kRowMajor, std::numeric_limits<float>::quiet_NaN());
  call_gemm(A, B, Z, 0.0f, 0.0f);
  for (float v : Z.storage) EXPECT_EQ(v, 0.0f);
}

TEST(Sgemm, KZero) {
  for (Layout lc : {Layout::kRowMajor, Layout::kColMajor, Layout::kStrided}) {
    Mat<float> A(5, 0, Layout::kRowMajor), B(0, 6, Layout::kRowMajor);
    Mat<float> C(5, 6, lc);
    fill_random(C, 5);
    Mat<float> C0 = C;
    call_gemm(A, B, C, 1.0f, 0.5f);
    for (int64_t i = 0; i < 5; ++i) {
      for (int64_t j = 0; j < 6; ++j) EXPECT_EQ(C(i, j), 0.5f * C0(i, j));
    }
    Mat<float> N(5, 6, lc, std::numeric_limits<float>::quiet_NaN());
    call_gemm(A, B, N, 1.0f, 0.0f);
    for (int64_t i = 0; i < 5; ++i) {
      for (int64_t j = 0; j < 6; ++j) EXPECT_EQ(N(i, j), 0.0f);
    }
  }
}

TEST(Sgemm, EmptyOutputIsNoOp) {
  float dummy = 7.0f;
  sgemm(0, 5, 5, 1.0f, &dummy, 1, 1, &dummy, 1, 1, 0.0f, &dummy, 1, 1);
  sgemm(5, 0, 5, 1.0f, &dummy, 1, 1, &dummy, 1, 1, 0.0f, &dummy, 1, 1);
  EXPECT_EQ(dummy, 7.0f);
}

TEST(Sgemm, ColumnMajorAndStridedC) {
  for (Layout lc : {Layout::kColMajor, Layout::kStrided, Layout::kReversed}) {
    for (Layout la : kAB) {
      for (Layout lb : kAB) {
        check_case<float>({33, 47, 65, la, lb, lc, 1.0, 0.0});
        check_case<float>({100, 31, 17, la, lb, lc, 0.5, 2.0});
      }
    }
  }
}

TEST(Sgemm, NonUnitAndNegativeStrides) {
  const Layout all[] = {Layout::kRowMajor, Layout::kColMajor, Layout::kStrided, Layout::kReversed};
  for (Layout la : all) {
    for (Layout lb : all) {
      for (Layout lc : {Layout::kRowMajor, Layout::kStrided}) {
        check_case<float>({37, 41, 53, la, lb, lc, 1.0, 0.0});
        check_case<float>({15, 65, 7, la, lb, lc, -2.0, 0.25});
      }
    }
  }
}

TEST(Sgemm, VectorShapes) {
  // GEMV-like shapes exercise the unused-stride normalization (extent-1 dimensions).
  for (Layout la : kAB) {
    for (Layout lb : kAB) {
      for (Layout lc : {Layout::kRowMajor, Layout::kColMajor}) {
        check_case<float>({1, 300, 200, la, lb, lc, 1.0, 0.0});
        check_case<float>({300, 1, 200, la, lb, lc, 1.0, 1.0});
        check_case<float>({50, 70, 1, la, lb, lc, 1.0, 0.0});
        check_case<float>({1, 1, 1000, la, lb, lc, 1.0, 0.0});
      }
    }
  }
}

TEST(Sgemm, Deterministic) {
  // Same inputs -> bitwise the same outputs, across calls and across thread counts.
  for (Layout la : kAB) {
    Mat<float> A(704, 512, la), B(512, 256, Layout::kColMajor);
    fill_random(A, 11);
    fill_random(B, 12);
    Mat<float> C1(704, 256, Layout::kRowMajor), C2 = C1, C3 = C1;
    call_gemm(A, B, C1, 1.0f, 0.0f);
    call_gemm(A, B, C2, 1.0f, 0.0f);
    const int saved = omp_get_max_threads();
    omp_set_num_threads(1);
    call_gemm(A, B, C3, 1.0f, 0.0f);
    omp_set_num_threads(saved);
    EXPECT_EQ(std::memcmp(C1.storage.data(), C2.storage.data(), C1.storage.size() * sizeof(float)), 0);
    EXPECT_EQ(std::memcmp(C1.storage.data(), C3.storage.data(), C1.storage.size() * sizeof(float)), 0);
  }
}

TEST(Sgemm, InsideParallelRegion) {
  // Called from every thread of a user's parallel region: must run on the calling thread, no nesting.
  constexpr int kThreads = 4;
  Mat<float> A(130, 90, Layout::kRowMajor), B(90, 70, Layout::kColMajor);
  fill_random(A, 21);
  fill_random(B, 22);
  std::vector<Mat<float>> Cs(kThreads, Mat<float>(130, 70, Layout::kRowMajor));
  Mat<float> want(130, 70, Layout::kRowMajor);
  call_gemm(A, B, want, 1.0f, 0.0f);
#pragma omp parallel for num_threads(kThreads)
  for (int t = 0; t < kThreads; ++t) call_gemm(A, B, Cs[size_t(t)], 1.0f, 0.0f);
  for (const auto& C : Cs) {
    EXPECT_EQ(std::memcmp(C.storage.data(), want.storage.data(), want.storage.size() * sizeof(float)), 0);
  }
}

// ---------------------------------------------------------------------------------------------------------

TEST(Dgemm, ShapesAllTransposes) {
  const int64_t sizes[] = {1, 7, 15, 17, 33, 65};
  for (int64_t M : sizes) {
    for (int64_t N : sizes) {
      for (Layout la : kAB) {
        for (Layout lb : kAB) check_case<double>({M, N, 31, la, lb, Layout::kRowMajor, 1.0, 0.0});
      }
    }
  }
  for (Layout la : kAB) {
    for (Layout lb : kAB) {
      check_case<double>({300, 200, 500, la, lb, Layout::kRowMajor, 1.0, 0.0});
      check_case<double>({64, 130, 257, la, lb, Layout::kColMajor, -1.5, 0.5});
    }
  }
}

TEST(Dgemm, StridesAlphaBetaKZero) {
  check_case<double>({37, 41, 53, Layout::kStrided, Layout::kReversed, Layout::kStrided, 1.0, 0.0});
  check_case<double>({37, 41, 53, Layout::kReversed, Layout::kStrided, Layout::kColMajor, 0.5, -1.0});
  check_case<double>({20, 20, 20, Layout::kRowMajor, Layout::kRowMajor, Layout::kRowMajor, 0.0, 3.0});
  Mat<double> A(4, 0, Layout::kRowMajor), B(0, 3, Layout::kRowMajor);
  Mat<double> C(4, 3, Layout::kRowMajor, std::numeric_limits<double>::quiet_NaN());
  call_gemm(A, B, C, 1.0, 0.0);
  for (double v : C.storage) EXPECT_EQ(v, 0.0);
}

TEST(Dgemm, Deterministic) {
  Mat<double> A(300, 400, Layout::kRowMajor), B(400, 200, Layout::kRowMajor);
  fill_random(A, 31);
  fill_random(B, 32);
  Mat<double> C1(300, 200, Layout::kRowMajor), C2 = C1;
  call_gemm(A, B, C1, 1.0, 0.0);
  call_gemm(A, B, C2, 1.0, 0.0);
  EXPECT_EQ(std::memcmp(C1.storage.data(), C2.storage.data(), C1.storage.size() * sizeof(double)), 0);
}

// ---------------------------------------------------------------------------------------------------------
// Batched: matrices are stored with a gap between consecutive items; each is checked against the reference.

template <class T>
void check_batched(int64_t batch, int64_t M, int64_t N, int64_t K, bool trans_a, bool trans_b, double alpha,
                   double beta) {
  SCOPED_TRACE("batch=" + std::to_string(batch) + " M=" + std::to_string(M) + " N=" + std::to_string(N) +
               " K=" + std::to_string(K) + " ta=" + std::to_string(trans_a) +
               " tb=" + std::to_string(trans_b));
  const Layout la = trans_a ? Layout::kColMajor : Layout::kRowMajor;
  const Layout lb = trans_b ? Layout::kColMajor : Layout::kRowMajor;
  std::vector<Mat<T>> As, Bs, Cs;
  for (int64_t b = 0; b < batch; ++b) {
    As.emplace_back(M, K, la);
    Bs.emplace_back(K, N, lb);
    Cs.emplace_back(M, N, Layout::kRowMajor);
    fill_random(As.back(), uint32_t(100 + 3 * b));
    fill_random(Bs.back(), uint32_t(101 + 3 * b));
    fill_random(Cs.back(), uint32_t(102 + 3 * b));
  }
  // Pack the items into strided batch buffers with a 5-element gap after each matrix.
  const int64_t sa = M * K + 5, sb = K * N + 5, sc = M * N + 5;
  std::vector<T> a(size_t(batch * sa)), bb(size_t(batch * sb)), c(size_t(batch * sc));
  for (int64_t b = 0; b < batch; ++b) {
    std::copy(As[size_t(b)].storage.begin(), As[size_t(b)].storage.end(), a.begin() + b * sa);
    std::copy(Bs[size_t(b)].storage.begin(), Bs[size_t(b)].storage.end(), bb.begin() + b * sb);
    std::copy(Cs[size_t(b)].storage.begin(), Cs[size_t(b)].storage.end(), c.begin() + b * sc);
  }
  const Mat<T> A0(M, K, la), B0(K, N, lb);  // only for the strides
  wm::gemm::gemm_batched<T>(batch, M, N, K, T(alpha), a.data(), A0.rs, A0.cs, sa, bb.data(), B0.rs, B0.cs, sb,
                            T(beta), c.data(), N, 1, sc);
  int64_t bad = 0;
  std::vector<double> ref, mag;
  for (int64_t b = 0; b < batch; ++b) {
    reference(As[size_t(b)], Bs[size_t(b)], Cs[size_t(b)], alpha, beta, ref, mag);
    for (int64_t i = 0; i < M * N; ++i) {
      const double got = double(c[size_t(b * sc + i)]);
      if (!(std::fabs(got - ref[size_t(i)]) <= tolerance<T>(K, mag[size_t(i)]))) {
        if (++bad <= 5)
          ADD_FAILURE() << "item " << b << " element " << i << ": " << got << " vs " << ref[size_t(i)];
      }
    }
  }
  EXPECT_EQ(bad, 0);
}

TEST(Batched, TinyManyItems) {
  // Attention-score-like shapes: parallel over the batch.
  check_batched<float>(512, 11, 11, 32, false, true, 0.125, 0.0);
  check_batched<float>(512, 11, 32, 11, false, false, 1.0, 0.0);
  check_batched<float>(37, 13, 17, 19, true, false, 1.0, 1.0);
}

TEST(Batched, LargeItems) {
  // Few big items: threaded inside each product.
  check_batched<float>(3, 200, 300, 400, false, true, 1.0, 0.0);
  check_batched<float>(1, 64, 256, 256, true, true, -1.0, 0.5);
}

TEST(Batched, DoubleAndEmpty) {
  check_batched<double>(9, 17, 15, 33, true, true, 2.0, -1.0);
  check_batched<float>(0, 5, 5, 5, false, false, 1.0, 0.0);
}

TEST(Batched, Deterministic) {
  const int64_t batch = 64, M = 11, N = 11, K = 32;
  std::vector<float> a(size_t(batch * M * K)), b(size_t(batch * K * N));
  std::mt19937 gen(7);
  std::uniform_real_distribution<float> dist(-1.0f, 1.0f);
  for (auto& v : a) v = dist(gen);
  for (auto& v : b) v = dist(gen);
  std::vector<float> c1(size_t(batch * M * N)), c2(c1.size());
  for (auto* c : {&c1, &c2}) {
    sgemm_batched(batch, M, N, K, 1.0f, a.data(), K, 1, M * K, b.data(), 1, K, K * N, 0.0f, c->data(), N, 1,
                  M * N);
  }
  EXPECT_EQ(std::memcmp(c1.data(), c2.data(), c1.size() * sizeof(float)), 0);
}

// ---------------------------------------------------------------------------------------------------------
// Fused row sums (gemm_fused): the product's bits equal plain gemm's, and the row sums of A equal a plain
// loop over k bit for bit, for every A layout, K split into several blocks, 1 and 2 threads.

template <class T>
void check_fused(int64_t M, int64_t N, int64_t K, Layout la, Layout lb, int threads, bool fresh,
                 double beta) {
  SCOPED_TRACE("M=" + std::to_string(M) + " N=" + std::to_string(N) + " K=" + std::to_string(K) +
               " A=" + name(la) + " B=" + name(lb) + " threads=" + std::to_string(threads) +
               (fresh ? " fresh" : " accumulate") + " beta=" + std::to_string(beta));
  Mat<T> A(M, K, la), B(K, N, lb);
  fill_random(A, 31);
  fill_random(B, 32);
  Mat<T> C0(M, N, Layout::kRowMajor);
  fill_random(C0, 33);
  Mat<T> plain = C0, fused = C0;
  const int saved = omp_get_max_threads();
  omp_set_num_threads(threads);
  call_gemm(A, B, plain, T(1), T(beta));
  std::vector<T> sums(static_cast<size_t>(M)), start(static_cast<size_t>(M));
  for (int64_t i = 0; i < M; ++i) start[size_t(i)] = fresh ? T(0) : T(0.25) * T(i % 7) - T(0.5);
  if (fresh) {
    std::fill(sums.begin(), sums.end(), std::numeric_limits<T>::quiet_NaN());
  } else {
    sums = start;
  }
  wm::gemm::GemmFusion<T> fusion;
  fusion.a_row_sums = sums.data();
  fusion.a_row_sums_fresh = fresh;
  wm::gemm::gemm_fused<T>(M, N, K, A.data(), A.rs, A.cs, B.data(), B.rs, B.cs, T(beta), fused.data(),
                          fused.rs, fusion);
  omp_set_num_threads(saved);
  EXPECT_EQ(std::memcmp(plain.storage.data(), fused.storage.data(), plain.storage.size() * sizeof(T)), 0);
  int64_t bad = 0;
  for (int64_t i = 0; i < M; ++i) {
    T s = start[size_t(i)];
    for (int64_t k = 0; k < K; ++k) s += A(i, k);
    if (sums[size_t(i)] != s && ++bad <= 5)
      ADD_FAILURE() << "row sum " << i << " = " << sums[size_t(i)] << ", want " << s;
  }
  EXPECT_EQ(bad, 0);
}

TEST(GemmFused, RowSumsAndProductMatchPlainGemm) {
  for (int threads : {1, 2}) {
    for (Layout la : {Layout::kRowMajor, Layout::kColMajor, Layout::kStrided}) {
      // 704 x 768 x 256 is a Transformer projection; K = 1100 spans three K blocks; N = 5000 two N blocks.
      check_fused<float>(704, 768, 256, la, Layout::kColMajor, threads, true, 0.0);
      check_fused<float>(45, 70, 1100, la, Layout::kRowMajor, threads, false, 1.0);
      check_fused<float>(13, 5000, 20, la, Layout::kRowMajor, threads, true, 0.0);
      check_fused<double>(100, 90, 700, la, Layout::kColMajor, threads, false, 0.5);
    }
  }
}

TEST(GemmFused, EmptyReductionAndEmptyOutput) {
  // K == 0: C = beta·C, the row sums are the start values.
  check_fused<float>(20, 30, 0, Layout::kRowMajor, Layout::kRowMajor, 2, false, 0.0);
  check_fused<float>(20, 30, 0, Layout::kRowMajor, Layout::kRowMajor, 2, true, 1.0);
  // N == 0: no C, but the row sums are computed.
  check_fused<float>(20, 0, 40, Layout::kColMajor, Layout::kRowMajor, 2, true, 0.0);
}

TEST(Templates, DispatchOnPointerType) {
  float af[6] = {1, 2, 3, 4, 5, 6}, bf[6] = {1, 0, 0, 1, 1, 1}, cf[4];
  // (2,3)·(3,2) with alpha given as a double literal: T is deduced from the pointers.
  wm::gemm::gemm(2, 2, 3, 1.0, af, 3, 1, bf, 2, 1, 0.0, cf, 2, 1);
  EXPECT_FLOAT_EQ(cf[0], 4);
  EXPECT_FLOAT_EQ(cf[1], 5);
  EXPECT_FLOAT_EQ(cf[2], 10);
  EXPECT_FLOAT_EQ(cf[3], 11);
  double ad[6] = {1, 2, 3, 4, 5, 6}, bd[6] = {1, 0, 0, 1, 1, 1}, cd[4];
  wm::gemm::gemm(2, 2, 3, 1.0f, ad, 3, 1, bd, 2, 1, 0.0f, cd, 2, 1);
  EXPECT_DOUBLE_EQ(cd[3], 11);
}

}  // namespace
