#include <gtest/gtest.h>
#include <cstring>

#include "core/autograd.h"
#include "core/ops/elementwise.h"
#include "core/ops/reduce.h"
#include "gradcheck.h"

using namespace wm;
using wm::testing::gradcheck;
using wm::testing::leaf;

TEST(Tensor, FactoriesShapesAndStrides) {
  Tensor t = Tensor::zeros({2, 3, 4});
  EXPECT_EQ(t.numel(), 24);
  EXPECT_EQ(t.strides(), (Shape{12, 4, 1}));
  EXPECT_TRUE(t.is_contiguous());
  EXPECT_EQ(t.dtype(), DType::F32);
  EXPECT_EQ(Tensor::ones({3}, DType::F64).to_vector(), (std::vector<double>{1, 1, 1}));
  EXPECT_EQ(Tensor::arange(4).to_vector(), (std::vector<double>{0, 1, 2, 3}));
  EXPECT_DOUBLE_EQ(Tensor::scalar(2.5).item(), 2.5);
  EXPECT_THROW(Tensor::from_vector({1, 2, 3}, {2, 2}), std::invalid_argument);
  EXPECT_THROW(Tensor::zeros({2, -1}), std::invalid_argument);
}

TEST(Tensor, ViewsShareStorageAndIndexCorrectly) {
  Tensor t = Tensor::arange(24, DType::F64).reshape({2, 3, 4});
  Tensor p = t.permute({2, 0, 1});
  EXPECT_EQ(p.shape(), (Shape{4, 2, 3}));
  EXPECT_FALSE(p.is_contiguous());
  EXPECT_DOUBLE_EQ(p.at({3, 1, 2}), t.at({1, 2, 3}));
  Tensor s = t.slice(2, 1, 4, 2);  // columns 1 and 3
  EXPECT_EQ(s.shape(), (Shape{2, 3, 2}));
  EXPECT_DOUBLE_EQ(s.at({1, 2, 1}), 23);
  Tensor n = t.narrow(1, 1, 2);
  EXPECT_DOUBLE_EQ(n.at({0, 0, 0}), 4);
  Tensor sel = t.select(0, 1);
  EXPECT_EQ(sel.shape(), (Shape{3, 4}));
  EXPECT_DOUBLE_EQ(sel.at({0, 0}), 12);
  EXPECT_EQ(t.unsqueeze(1).shape(), (Shape{2, 1, 3, 4}));
  EXPECT_EQ(t.unsqueeze(1).squeeze(1).shape(), (Shape{2, 3, 4}));
  EXPECT_EQ(t.flatten(1).shape(), (Shape{2, 12}));
  EXPECT_EQ(t.reshape({-1, 4}).shape(), (Shape{6, 4}));
  // Writing through a view changes the base.
  {
    NoGradGuard ng;
    sel.fill_(-1);
  }
  EXPECT_DOUBLE_EQ(t.at({1, 0, 0}), -1);
  EXPECT_DOUBLE_EQ(t.at({0, 0, 0}), 0);
  // Contiguous copy of a permuted view lays elements out in the new order.
  Tensor c = Tensor::arange(6, DType::F64).reshape({2, 3}).transpose(0, 1).contiguous();
  EXPECT_EQ(c.to_vector(), (std::vector<double>{0, 3, 1, 4, 2, 5}));
  EXPECT_THROW(Tensor::zeros({2, 3}).transpose(0, 1).view({6}), std::invalid_argument);
  EXPECT_EQ(Tensor::zeros({2, 3}).transpose(0, 1).reshape({6}).shape(), (Shape{6}));
  EXPECT_THROW(t.narrow(1, 2, 5), std::invalid_argument);
  EXPECT_THROW(t.permute({0, 0, 1}), std::invalid_argument);
}

TEST(Tensor, ExpandBroadcastsWithZeroStrides) {
  Tensor a = Tensor::from_vector({1, 2, 3}, {3, 1}, DType::F64);
  Tensor e = a.expand({2, 3, 4});
  EXPECT_EQ(e.strides()[0], 0);
  EXPECT_EQ(e.strides()[2], 0);
  EXPECT_DOUBLE_EQ(e.at({1, 2, 3}), 3);
  EXPECT_THROW(a.expand({2, 4}), std::invalid_argument);
  EXPECT_EQ(broadcast_shapes({5, 1, 3}, {4, 1}, "t"), (Shape{5, 4, 3}));
}

TEST(Tensor, ViewGradients) {
  Tensor x = leaf({2, 3, 4}, 1);
  EXPECT_TRUE(gradcheck([&] { return x.permute({2, 0, 1}) * 2.0; }, {x}));
  EXPECT_TRUE(gradcheck([&] { return x.slice(2, 0, 4, 2).transpose(0, 1); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return x.select(1, 2).narrow(1, 1, 2); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return x.transpose(0, 2).reshape({4, 6}); }, {x}));
  EXPECT_TRUE(gradcheck([&] { return x.unsqueeze(0).squeeze(0).flatten(); }, {x}));
  Tensor v = leaf({3, 1}, 2);
  EXPECT_TRUE(gradcheck([&] { return v.expand({2, 3, 4}).contiguous(); }, {v}));
  EXPECT_TRUE(gradcheck([&] { return x.to(DType::F32).to(DType::F64); }, {x}, {1e-3, 1e-4, 1e-3}));
}

TEST(Rng, DeterministicForASeed) {
  Rng a(42), b(42), c(43);
  Tensor ta = Tensor::randn({100}, a), tb = Tensor::randn({100}, b), tc = Tensor::randn({100}, c);
  EXPECT_EQ(ta.to_vector(), tb.to_vector());
  EXPECT_NE(ta.to_vector(), tc.to_vector());
  // Moments of the normal stream are sane.
  Rng r(1);
  double s = 0, s2 = 0;
  for (int i = 0; i < 100000; ++i) {
    double v = r.normal();
    s += v, s2 += v * v;
  }
  EXPECT_NEAR(s / 1e5, 0, 0.02);
  EXPECT_NEAR(s2 / 1e5, 1, 0.02);
  // A restored state continues the same stream.
  Rng d(9);
  d.normal();
  Rng::State st = d.state();
  double next = d.normal();
  Rng e(0);
  e.set_state(st);
  EXPECT_EQ(e.normal(), next);
}

TEST(Memory, PoolReusesFreedBlocks) {
  auto& pool = CachingAllocator::instance();
  { Tensor warm = Tensor::empty({1 << 20}); }
  AllocatorStats before = pool.stats();
  for (int i = 0; i < 10; ++i) {
    Tensor t = Tensor::empty({1 << 20});
    t.fill_(1.0);
  }
  AllocatorStats after = pool.stats();
  EXPECT_EQ(after.system_allocations, before.system_allocations);
  EXPECT_GE(after.cache_hits, before.cache_hits + 10);
  EXPECT_EQ(CachingAllocator::size_class(1000), 1024u);
  EXPECT_GE(CachingAllocator::size_class(5000), 5000u);
  EXPECT_LE(CachingAllocator::size_class(1 << 20 | 1), (1u << 20) * 9 / 8);
}

TEST(Memory, LargeBlocksAreDisjointAlignedAndGoBackWhenIdle) {
  auto& pool = CachingAllocator::instance();
  pool.empty_cache();
  const size_t carved_before = pool.stats().bytes_carved;
  // Sizes around the 64 KB threshold and one larger than a whole chunk.
  const std::vector<size_t> sizes = {(64 << 10) - 4, 64 << 10, 300 << 10, 3 << 20, 300 << 20};
  {
    std::vector<std::unique_ptr<Storage>> blocks;
    for (size_t bytes : sizes) blocks.push_back(std::make_unique<Storage>(bytes));
    for (size_t b = 0; b < blocks.size(); ++b) {
      EXPECT_EQ(reinterpret_cast<uintptr_t>(blocks[b]->data()) % 64, 0u) << sizes[b];
      std::memset(blocks[b]->data(), int(b + 1), sizes[b]);
    }
    // Every block still holds its own pattern: none overlaps another.
    for (size_t b = 0; b < blocks.size(); ++b) {
      const auto* d = static_cast<const unsigned char*>(blocks[b]->data());
      EXPECT_EQ(d[0], b + 1);
      EXPECT_EQ(d[sizes[b] - 1], b + 1);
    }
    if (CachingAllocator::carves(sizes.back())) {
      EXPECT_GT(pool.stats().bytes_carved, carved_before + (300u << 20));
    }
    // A cached block is handed out again, and empty_cache keeps a chunk whose block is in use.
    const void* first = blocks[2]->data();
    blocks[2].reset();
    Storage again(300 << 10);
    EXPECT_EQ(again.data(), first);
    pool.empty_cache();
    std::memset(again.data(), 7, 300 << 10);
  }
  // Nothing of this test is in use any more: its chunks go back to the system.
  pool.empty_cache();
  const size_t carved_after = pool.stats().bytes_carved;
  if (carved_before == 0) {
    EXPECT_EQ(carved_after, 0u);
  } else {  // blocks of earlier tests keep the chunk they share with this test's small blocks
    EXPECT_LT(carved_after, carved_before + (300u << 20));
  }
  EXPECT_FALSE(CachingAllocator::carves(4096));
}

TEST(Autograd, AccumulatesAcrossBackwardCallsAndFreesGraph) {
  Tensor x = Tensor::from_vector({1, 2, 3}, {3}, DType::F64).set_requires_grad();
  Tensor y = sum(x * x);
  y.backward();
  EXPECT_EQ(x.grad().to_vector(), (std::vector<double>{2, 4, 6}));
  EXPECT_EQ(y.grad_fn(), nullptr) << "graph must be freed after backward";
  sum(x * 3.0).backward();
  EXPECT_EQ(x.grad().to_vector(), (std::vector<double>{5, 7, 9}));
  // retain_graph keeps the graph for a second sweep.
  x.clear_grad();
  Tensor z = sum(exp(x));
  z.backward(Tensor(), true);
  EXPECT_NE(z.grad_fn(), nullptr);
  z.backward();
  EXPECT_NEAR(x.grad().to_vector()[0], 2 * std::exp(1.0), 1e-12);
}

TEST(Autograd, NoGradAndDetach) {
  Tensor x = Tensor::ones({2}, DType::F64).set_requires_grad();
  {
    NoGradGuard ng;
    Tensor y = x * 2.0;
    EXPECT_FALSE(y.requires_grad());
  }
  EXPECT_TRUE(grad_enabled());
  Tensor d = (x * 2.0).detach();
  EXPECT_FALSE(d.requires_grad());
  EXPECT_THROW(sum(d).backward(), std::invalid_argument);
  EXPECT_THROW((x * 2.0).backward(), std::invalid_argument) << "non-scalar needs an explicit gradient";
  // A branch through detach receives no gradient.
  Tensor y = sum(x * x.detach());
  y.backward();
  EXPECT_EQ(x.grad().to_vector(), (std::vector<double>{1, 1}));
}

TEST(Autograd, DiamondGraphSumsBothPaths) {
  Tensor x = leaf({3}, 5);
  EXPECT_TRUE(gradcheck(
      [&] {
        Tensor h = tanh(x);
        return h * exp(h) + h;
      },
      {x}));
}

// The harness itself must catch the two bugs it exists for.
namespace {
struct OverwritingNode : Node {
  const char* name() const override { return "overwrite"; }
  void backward(const Tensor& g) override { grad_buffer(inputs[0]).copy_(g); }  // `=` instead of `+=`
};
struct WrongDerivativeNode : Node {
  const char* name() const override { return "wrong"; }
  void backward(const Tensor& g) override { accumulate_(grad_buffer(inputs[0]), g * 1.5); }
};
template <class N>
Tensor identity_with(const Tensor& x) {
  Tensor y = x.detach().clone();
  record<N>(y, {x});
  return y;
}
}  // namespace

TEST(GradCheck, DetectsOverwriteAndWrongDerivative) {
  Tensor x = leaf({4}, 9);
  EXPECT_FALSE(gradcheck([&] { return identity_with<OverwritingNode>(x); }, {x}));
  EXPECT_FALSE(gradcheck([&] { return identity_with<WrongDerivativeNode>(x); }, {x}));
}
