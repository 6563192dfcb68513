#pragma once
// First-order optimizers over named parameters, with PyTorch's update rules, and gradient clipping.
//
// Parameters are leaf tensors updated in place. A parameter whose grad is undefined is skipped (its state
// and its per-parameter step count stay unchanged), as in PyTorch. State buffers are created once, on a
// parameter's first update; steps never allocate afterwards. Float32 and float64 parameters are supported.
//
// State (for checkpoints) is a list of NamedTensor keyed by parameter name:
//   "step"                 float64 scalar: number of step() calls
//   "<param>.step"         float64 scalar: number of updates this parameter has received (PyTorch's
//                          per-parameter step; Adam's bias correction uses it)
//   "<param>.<buffer>"     the parameter's shape: SGD "momentum_buffer" (when momentum != 0),
//                          Adam/AdamW "exp_avg" and "exp_avg_sq"
// Parameters that have not been updated yet have no entries. Prefix the names (e.g. "optim.") to store
// them next to model weights in one safetensors file.
#include <cstdint>
#include <string>
#include <vector>

#include "core/safetensors.h"
#include "core/tensor.h"

namespace wm {

struct ParamRef {
  std::string name;
  Tensor param;
};

class Optimizer {
 public:
  // Throws std::invalid_argument for an empty list, undefined, non-leaf or non-contiguous parameters,
  // and empty or duplicate names.
  Optimizer(std::vector<ParamRef> params, double lr, const char* kind);
  virtual ~Optimizer() = default;
  Optimizer(const Optimizer&) = delete;
  Optimizer& operator=(const Optimizer&) = delete;

  virtual void step() = 0;
  // Zeroes every defined gradient in place (buffers are kept and reused); undefined ones stay undefined.
  // Clears every gradient before the next backward. By default the gradients are released (as PyTorch's
  // set_to_none): the next backward then writes them without a zero fill, and the caching allocator hands
  // the same memory back. With set_to_none = false the buffers are kept and zero-filled.
  void zero_grad(bool set_to_none = true);

  double lr() const { return lr_; }
  void set_lr(double lr);
  int64_t step_count() const { return step_count_; }
  const std::vector<ParamRef>& params() const { return params_; }

  // The returned buffer tensors alias the live state: save (or clone) them before the next step().
  virtual std::vector<NamedTensor> state() const;
  // Restores state saved by an optimizer of the same kind over parameters with the same names and shapes.
  // Checks everything before changing anything; throws std::runtime_error listing each unexpected key,
  // mis-shaped tensor, missing "step" and parameter with partial state. Buffer dtypes are converted to the
  // parameter's dtype.
  virtual void load_state(const std::vector<NamedTensor>& state);

 protected:
  struct Slot {
    int64_t steps = 0;            // 0: the parameter has no state yet
    std::vector<Tensor> buffers;  // one per buffer_names() entry, allocated on first update
  };
  virtual std::vector<std::string> buffer_names() const = 0;
  // The parameter's gradient as a contiguous tensor of its dtype, or undefined when it has none.
  Tensor grad_of(size_t i) const;
  // Slot i with its buffers allocated (zero-filled) if they are not yet.
  Slot& slot(size_t i);

  std::vector<ParamRef> params_;
  std::vector<Slot> slots_;
  double lr_;
  int64_t step_count_ = 0;
  const char* kind_;
};

struct SGDOptions {
  double lr = 1e-2;
  double momentum = 0;
  double dampening = 0;
  double weight_decay = 0;  // L2: added to the gradient
  bool nesterov = false;    // requires momentum > 0 and dampening == 0
};

// PyTorch torch.optim.SGD:
//   d = g + wd * p
//   b = d on a parameter's first update, else momentum * b + (1 - dampening) * d
//   d = nesterov ? d + momentum * b : b          (when momentum != 0)
//   p -= lr * d
class SGD : public Optimizer {
 public:
  SGD(std::vector<ParamRef> params, const SGDOptions& options);
  void step() override;
  const SGDOptions& options() const { return opt_; }

 protected:
  std::vector<std::string> buffer_names() const override;

 private:
  SGDOptions opt_;
};

struct AdamOptions {
  double lr = 1e-3;
  double beta1 = 0.9, beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 0;  // Adam: L2 added to the gradient
};

struct AdamWOptions {
  double lr = 1e-3;
  double beta1 = 0.9, beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 1e-2;  // AdamW: decoupled, p *= 1 - lr * wd before the Adam update
};

namespace detail {
// Shared body of Adam and AdamW (PyTorch's single-tensor implementation), with t = the parameter's step:
//   g += wd * p  (Adam)       p *= 1 - lr * wd  (AdamW)
//   m = beta1 * m + (1 - beta1) * g
//   v = beta2 * v + (1 - beta2) * g * g
//   p -= lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
class AdamBase : public Optimizer {
 public:
  void step() override;

 protected:
  AdamBase(std::vector<ParamRef> params, const AdamWOptions& options, bool decoupled, const char* kind);
  std::vector<std::string> buffer_names() const override;
  AdamWOptions opt_;
  bool decoupled_;
};
}  // namespace detail

class Adam : public detail::AdamBase {
 public:
  Adam(std::vector<ParamRef> params, const AdamOptions& options);
  AdamOptions options() const { return {opt_.lr, opt_.beta1, opt_.beta2, opt_.eps, opt_.weight_decay}; }
};

class AdamW : public detail::AdamBase {
 public:
  AdamW(std::vector<ParamRef> params, const AdamWOptions& options);
  const AdamWOptions& options() const { return opt_; }
};

// Global L2 norm of all defined gradients (accumulated in double, in a fixed order independent of the thread
// count); when it exceeds max_norm the gradients are scaled in place by max_norm / (norm + 1e-6) (PyTorch's
// clip_grad_norm_). Returns the norm before clipping.
// A non-finite norm (a NaN or inf gradient) leaves the gradients untouched: by default it is returned so the
// caller can skip the step (check std::isfinite); with error_if_nonfinite it throws std::runtime_error naming
// the first parameter whose gradient is not finite.
double clip_grad_norm(const std::vector<ParamRef>& params, double max_norm, bool error_if_nonfinite = false);

}  // namespace wm
