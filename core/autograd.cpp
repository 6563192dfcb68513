#include "core/autograd.h"

#include <stdexcept>
#include <unordered_set>

namespace wm {

namespace {
thread_local bool g_grad_enabled = true;
}

bool grad_enabled() { return g_grad_enabled; }
NoGradGuard::NoGradGuard() : previous_(g_grad_enabled) { g_grad_enabled = false; }
NoGradGuard::~NoGradGuard() { g_grad_enabled = previous_; }

bool needs_history(std::initializer_list<const Tensor*> inputs) {
  if (!g_grad_enabled) return false;
  for (const Tensor* t : inputs)
    if (t && t->defined() && t->requires_grad()) return true;
  return false;
}

bool needs_history(const std::vector<Tensor>& inputs) {
  if (!g_grad_enabled) return false;
  for (const Tensor& t : inputs)
    if (t.defined() && t.requires_grad()) return true;
  return false;
}

void set_history(const Tensor& out, std::shared_ptr<Node> node) { out.impl()->grad_fn = std::move(node); }

Tensor grad_buffer(const Tensor& t) {
  TensorImpl* impl = t.impl();
  if (!impl->grad) impl->grad = Tensor::zeros(impl->shape, impl->dtype).impl_ptr();
  return Tensor(impl->grad);
}

Tensor grad_target(const Tensor& t, bool& fresh) {
  TensorImpl* impl = t.impl();
  fresh = !impl->grad;
  if (fresh) impl->grad = Tensor::empty(impl->shape, impl->dtype).impl_ptr();
  return Tensor(impl->grad);
}

void run_backward(const Tensor& root, const Tensor& grad, bool retain_graph) {
  if (!root.requires_grad())
    throw std::invalid_argument("backward: tensor " + root.str() + " does not require grad");
  Tensor seed = grad;
  if (!seed.defined()) {
    if (root.numel() != 1)
      throw std::invalid_argument("backward: implicit gradient needs a one-element tensor, got " +
                                  root.str());
    seed = Tensor::ones(root.shape(), root.dtype());
  } else if (seed.shape() != root.shape()) {
    throw std::invalid_argument("backward: gradient shape " + seed.shape().str() + " does not match " +
                                root.shape().str());
  }

  // Iterative post-order DFS: children (inputs) before parents, then walk it backwards.
  std::vector<std::shared_ptr<TensorImpl>> order;
  std::unordered_set<TensorImpl*> visited;
  struct Frame {
    std::shared_ptr<TensorImpl> impl;
    size_t next_input;
  };
  std::vector<Frame> stack;
  stack.push_back({root.impl_ptr(), 0});
  visited.insert(root.impl());
  while (!stack.empty()) {
    Frame& f = stack.back();
    Node* node = f.impl->grad_fn.get();
    if (node && f.next_input < node->inputs.size()) {
      const Tensor& in = node->inputs[f.next_input++];
      if (in.defined() && in.requires_grad() && visited.insert(in.impl()).second)
        stack.push_back({in.impl_ptr(), 0});
      continue;
    }
    order.push_back(f.impl);
    stack.pop_back();
  }

  if (root.impl()->grad) {
    accumulate_(grad_buffer(root), seed);
  } else {  // the common case: the seed becomes the root's gradient without a zero-fill and an add
    Tensor g = Tensor::empty(root.shape(), root.dtype());
    g.copy_(seed);
    root.impl()->grad = g.impl_ptr();
  }
  for (auto it = order.rbegin(); it != order.rend(); ++it) {
    TensorImpl* impl = it->get();
    if (!impl->grad_fn) continue;  // a leaf: its gradient stays
    if (impl->grad) impl->grad_fn->backward(Tensor(impl->grad));
    impl->grad.reset();  // gradients of intermediate tensors are not kept
    if (!retain_graph) impl->grad_fn.reset();
  }
}

}  // namespace wm
