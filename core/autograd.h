#pragma once
// Reverse-mode autograd. Every differentiable op that sees an input needing gradients records a Node
// on its output; backward() walks the graph in reverse topological order and each Node accumulates
// (+=) its contribution into its inputs' gradient buffers. The graph is freed after the sweep.
#include <memory>
#include <vector>

#include "core/tensor.h"

namespace wm {

class Node {
 public:
  virtual ~Node() = default;
  virtual const char* name() const = 0;
  // `grad_out` is contiguous, with the output's shape and dtype. Implementations add into
  // grad_buffer(inputs[i]) for every input that requires_grad().
  virtual void backward(const Tensor& grad_out) = 0;
  std::vector<Tensor> inputs;  // in the op's argument order; entries may be undefined
};

// Whether ops record history on this thread (false inside a NoGradGuard).
bool grad_enabled();

class NoGradGuard {
 public:
  NoGradGuard();
  ~NoGradGuard();
  NoGradGuard(const NoGradGuard&) = delete;
  NoGradGuard& operator=(const NoGradGuard&) = delete;

 private:
  bool previous_;
};

// True when grad mode is on and any of the inputs requires gradients.
bool needs_history(std::initializer_list<const Tensor*> inputs);
bool needs_history(const std::vector<Tensor>& inputs);

// Attaches `node` (whose inputs are already set) as the producer of `out`.
void set_history(const Tensor& out, std::shared_ptr<Node> node);

// The gradient buffer of `t`: contiguous, t's shape and dtype, created zero-filled on first use.
Tensor grad_buffer(const Tensor& t);

// grad_buffer(t) for an op that is about to write all of it: when t has no gradient yet the buffer is
// created WITHOUT the zero fill and `fresh` is set, and the caller must store every element (the same
// as adding into zeros) instead of adding. Saves a memset and a read of every activation gradient.
Tensor grad_target(const Tensor& t, bool& fresh);

// Helper for ops: builds node N with the given inputs and attaches it to `out` when history is needed.
template <class N, class... Args>
N* record(const Tensor& out, std::vector<Tensor> inputs, Args&&... args) {
  if (!needs_history(inputs)) return nullptr;
  auto node = std::make_shared<N>(std::forward<Args>(args)...);
  node->inputs = std::move(inputs);
  N* raw = node.get();
  set_history(out, std::move(node));
  return raw;
}

void run_backward(const Tensor& root, const Tensor& grad, bool retain_graph);

}  // namespace wm
