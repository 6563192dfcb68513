#include "core/optim.h"

#include <immintrin.h>

#include <cmath>
#include <cstring>
#include <set>
#include <stdexcept>
#include <type_traits>
#include <unordered_map>

#include "core/autograd.h"
#include "core/parallel.h"
#include "core/strided.h"

namespace wm {

namespace {

std::string squote(const std::string& s) { return "'" + s + "'"; }

void check_hyper(bool ok, const char* kind, const std::string& what) {
  if (!ok) throw std::invalid_argument(std::string(kind) + ": invalid " + what);
}

// Calls f(std::bool_constant<b>) so that loop-invariant options become compile-time branches.
template <class F>
void with_flag(bool b, F&& f) {
  if (b)
    f(std::true_type{});
  else
    f(std::false_type{});
}

}  // namespace

// ---------------------------------------------------------------------------------------------- Optimizer

Optimizer::Optimizer(std::vector<ParamRef> params, double lr, const char* kind)
    : params_(std::move(params)), slots_(params_.size()), lr_(lr), kind_(kind) {
  const std::string k = kind;
  if (params_.empty()) throw std::invalid_argument(k + ": empty parameter list");
  check_hyper(std::isfinite(lr) && lr >= 0, kind, "learning rate " + std::to_string(lr));
  std::set<std::string> names;
  std::set<const TensorImpl*> impls;
  for (const ParamRef& p : params_) {
    if (p.name.empty()) throw std::invalid_argument(k + ": parameter with an empty name");
    if (!names.insert(p.name).second)
      throw std::invalid_argument(k + ": duplicate parameter name " + squote(p.name));
    if (!p.param.defined())
      throw std::invalid_argument(k + ": parameter " + squote(p.name) + " is undefined");
    if (!p.param.is_leaf())
      throw std::invalid_argument(k + ": parameter " + squote(p.name) + " " + p.param.str() +
                                  " is not a leaf");
    if (!p.param.is_contiguous())
      throw std::invalid_argument(k + ": parameter " + squote(p.name) + " " + p.param.str() +
                                  " is not contiguous");
    if (!impls.insert(p.param.impl()).second)
      throw std::invalid_argument(k + ": parameter " + squote(p.name) +
                                  " is listed twice under different names");
  }
}

void Optimizer::set_lr(double lr) {
  check_hyper(std::isfinite(lr) && lr >= 0, kind_, "learning rate " + std::to_string(lr));
  lr_ = lr;
}

void Optimizer::zero_grad(bool set_to_none) {
  for (const ParamRef& p : params_) {
    Tensor g = p.param.grad();
    if (!g.defined()) continue;
    if (set_to_none) {
      Tensor(p.param).clear_grad();
      continue;
    }
    if (g.is_contiguous()) {
      char* d = static_cast<char*>(g.raw_data());
      const int64_t bytes = g.numel() * int64_t(dtype_size(g.dtype()));
      parallel_for(bytes, bytes / 4, [&](int64_t b, int64_t e) { std::memset(d + b, 0, size_t(e - b)); });
    } else {
      g.zero_();
    }
  }
}

Tensor Optimizer::grad_of(size_t i) const {
  const ParamRef& p = params_[i];
  Tensor g = p.param.grad();
  if (!g.defined()) return g;
  if (g.dtype() != p.param.dtype())
    throw std::invalid_argument(std::string(kind_) + ": gradient " + g.str() + " of parameter " +
                                squote(p.name) + " " + p.param.str() + " has a different dtype");
  if (!g.is_contiguous()) {
    NoGradGuard ng;
    g = g.contiguous();  // only for hand-set strided grads; grad_buffer() ones are contiguous
  }
  return g;
}

Optimizer::Slot& Optimizer::slot(size_t i) {
  Slot& s = slots_[i];
  if (s.buffers.empty())
    for (size_t b = 0, n = buffer_names().size(); b < n; ++b)
      s.buffers.push_back(Tensor::zeros(params_[i].param.shape(), params_[i].param.dtype()));
  return s;
}

std::vector<NamedTensor> Optimizer::state() const {
  std::vector<NamedTensor> out;
  out.push_back({"step", Tensor::scalar(double(step_count_), DType::F64)});
  const std::vector<std::string> bufs = buffer_names();
  for (size_t i = 0; i < params_.size(); ++i) {
    const Slot& s = slots_[i];
    if (s.steps == 0) continue;
    out.push_back({params_[i].name + ".step", Tensor::scalar(double(s.steps), DType::F64)});
    for (size_t b = 0; b < bufs.size(); ++b) out.push_back({params_[i].name + "." + bufs[b], s.buffers[b]});
  }
  return out;
}

void Optimizer::load_state(const std::vector<NamedTensor>& state) {
  const std::vector<std::string> bufs = buffer_names();
  const int per_param = int(bufs.size()) + 1;  // index 0: "<param>.step", 1..: buffers
  std::unordered_map<std::string, std::pair<size_t, int>> expected;
  for (size_t i = 0; i < params_.size(); ++i) {
    expected[params_[i].name + ".step"] = {i, 0};
    for (size_t b = 0; b < bufs.size(); ++b) expected[params_[i].name + "." + bufs[b]] = {i, int(b) + 1};
  }
  std::vector<std::string> problems, unexpected;
  std::vector<std::vector<const Tensor*>> found(params_.size(),
                                                std::vector<const Tensor*>(per_param, nullptr));
  const Tensor* global = nullptr;
  // Step counts are stored as float64 scalars; they must be exact non-negative integers.
  auto count_of = [&](const NamedTensor& nt, bool positive, int64_t& out) {
    if (nt.tensor.numel() != 1) {
      problems.push_back(squote(nt.name) + " has shape " + nt.tensor.shape().str() + ", expected a scalar");
      return false;
    }
    double v = nt.tensor.item();
    if (!(v >= (positive ? 1 : 0)) || v > 9007199254740992.0 || v != std::floor(v)) {
      problems.push_back(squote(nt.name) + " is " + std::to_string(v) + ", expected a" +
                         (positive ? " positive" : " non-negative") + " integer step count");
      return false;
    }
    out = int64_t(v);
    return true;
  };
  int64_t global_steps = 0;
  std::vector<int64_t> steps(params_.size(), 0);
  for (const NamedTensor& nt : state) {
    if (!nt.tensor.defined()) {
      problems.push_back(squote(nt.name) + " is undefined");
      continue;
    }
    if (nt.name == "step") {
      if (global) problems.push_back("duplicate key 'step'");
      global = &nt.tensor;
      count_of(nt, false, global_steps);
      continue;
    }
    auto it = expected.find(nt.name);
    if (it == expected.end()) {
      unexpected.push_back(nt.name);
      continue;
    }
    auto [i, k] = it->second;
    if (found[i][k]) {
      problems.push_back("duplicate key " + squote(nt.name));
      continue;
    }
    found[i][k] = &nt.tensor;
    if (k == 0) {
      count_of(nt, true, steps[i]);
    } else if (nt.tensor.shape() != params_[i].param.shape()) {
      problems.push_back(squote(nt.name) + " has shape " + nt.tensor.shape().str() + ", expected " +
                         params_[i].param.shape().str() + " (parameter " + squote(params_[i].name) + ")");
    }
  }
  if (!global) problems.push_back("missing key 'step'");
  for (size_t i = 0; i < params_.size(); ++i) {
    int present = 0;
    for (const Tensor* t : found[i]) present += t != nullptr;
    if (present == 0 || present == per_param) continue;
    std::string missing;
    for (int k = 0; k < per_param; ++k)
      if (!found[i][k])
        missing +=
            (missing.empty() ? "" : ", ") + squote(params_[i].name + "." + (k == 0 ? "step" : bufs[k - 1]));
    problems.push_back("parameter " + squote(params_[i].name) + " has partial state, missing " + missing);
  }
  if (!unexpected.empty()) {
    std::string u;
    for (size_t j = 0; j < unexpected.size() && j < 20; ++j) u += (j ? ", " : "") + squote(unexpected[j]);
    if (unexpected.size() > 20) u += " and " + std::to_string(unexpected.size() - 20) + " more";
    problems.push_back("unexpected keys " + u);
  }
  if (!problems.empty()) {
    std::string msg = std::string(kind_) + "::load_state: ";
    for (size_t j = 0; j < problems.size(); ++j) msg += (j ? "; " : "") + problems[j];
    throw std::runtime_error(msg);
  }

  NoGradGuard ng;
  step_count_ = global_steps;
  for (size_t i = 0; i < params_.size(); ++i) {
    if (!found[i][0]) {
      slots_[i] = Slot{};  // no saved state: the next update starts fresh
      continue;
    }
    Slot& s = slot(i);
    s.steps = steps[i];
    for (int k = 1; k < per_param; ++k) s.buffers[k - 1].copy_(*found[i][k]);
  }
}

// ---------------------------------------------------------------------------------------------- SGD

SGD::SGD(std::vector<ParamRef> params, const SGDOptions& o)
    : Optimizer(std::move(params), o.lr, "SGD"), opt_(o) {
  check_hyper(std::isfinite(o.momentum) && o.momentum >= 0, "SGD", "momentum " + std::to_string(o.momentum));
  check_hyper(std::isfinite(o.dampening), "SGD", "dampening " + std::to_string(o.dampening));
  check_hyper(std::isfinite(o.weight_decay) && o.weight_decay >= 0, "SGD",
              "weight_decay " + std::to_string(o.weight_decay));
  if (o.nesterov && (o.momentum <= 0 || o.dampening != 0))
    throw std::invalid_argument("SGD: nesterov momentum requires momentum > 0 and dampening == 0");
}

std::vector<std::string> SGD::buffer_names() const {
  if (opt_.momentum != 0) return {"momentum_buffer"};
  return {};
}

namespace {

// p, g, buf (n,) — one parameter's flat data. buf is null without momentum.
// Every multiply-add is an explicit fma so the vectorized body and the scalar remainder round identically and
// the result never depends on where thread chunks end.
template <class T, bool kDecay, bool kMomentum, bool kNesterov>
void sgd_update(T* __restrict p, const T* __restrict g, T* __restrict buf, int64_t n, bool first, double lr_d,
                double wd_d, double mom_d, double damp_d) {
  const T neg_lr = T(-lr_d), wd = T(wd_d), mom = T(mom_d), keep = T(1 - damp_d);
  parallel_for(n, n * 4, [&](int64_t b, int64_t e) {
    if (first) {
      WM_SIMD
      for (int64_t i = b; i < e; ++i) {
        T d = kDecay ? std::fma(wd, p[i], g[i]) : g[i];
        if constexpr (kMomentum) {
          buf[i] = d;
          if constexpr (kNesterov) d = std::fma(mom, d, d);
        }
        p[i] = std::fma(neg_lr, d, p[i]);
      }
    } else {
      WM_SIMD
      for (int64_t i = b; i < e; ++i) {
        T d = kDecay ? std::fma(wd, p[i], g[i]) : g[i];
        if constexpr (kMomentum) {
          const T m = std::fma(mom, buf[i], keep * d);
          buf[i] = m;
          d = kNesterov ? std::fma(mom, m, d) : m;
        }
        p[i] = std::fma(neg_lr, d, p[i]);
      }
    }
  });
}

}  // namespace

void SGD::step() {
  const bool momentum = opt_.momentum != 0;
  for (size_t i = 0; i < params_.size(); ++i) {
    Tensor g = grad_of(i);
    if (!g.defined()) continue;
    Slot& s = slot(i);
    const bool first = s.steps == 0;
    const Tensor& p = params_[i].param;
    WM_DISPATCH(p.dtype(), T, {
      T* pd = p.data<T>();
      const T* gd = g.data<T>();
      T* bd = momentum ? s.buffers[0].data<T>() : nullptr;
      with_flag(opt_.weight_decay != 0, [&](auto decay) {
        with_flag(momentum, [&](auto mom) {
          with_flag(opt_.nesterov, [&](auto nest) {
            sgd_update<T, decltype(decay)::value, decltype(mom)::value,
                       decltype(mom)::value&& decltype(nest)::value>(
                pd, gd, bd, p.numel(), first, lr_, opt_.weight_decay, opt_.momentum, opt_.dampening);
          });
        });
      });
    });
    ++s.steps;
  }
  ++step_count_;
}

// ---------------------------------------------------------------------------------------------- Adam, AdamW

namespace detail {

AdamBase::AdamBase(std::vector<ParamRef> params, const AdamWOptions& o, bool decoupled, const char* kind)
    : Optimizer(std::move(params), o.lr, kind), opt_(o), decoupled_(decoupled) {
  check_hyper(o.beta1 >= 0 && o.beta1 < 1, kind, "beta1 " + std::to_string(o.beta1));
  check_hyper(o.beta2 >= 0 && o.beta2 < 1, kind, "beta2 " + std::to_string(o.beta2));
  check_hyper(std::isfinite(o.eps) && o.eps >= 0, kind, "eps " + std::to_string(o.eps));
  check_hyper(std::isfinite(o.weight_decay) && o.weight_decay >= 0, kind,
              "weight_decay " + std::to_string(o.weight_decay));
}

std::vector<std::string> AdamBase::buffer_names() const { return {"exp_avg", "exp_avg_sq"}; }

}  // namespace detail

namespace {

struct AdamCoeffs {
  double beta1, beta2, eps;
  double wd;         // L2 coefficient (Adam) or 0
  double decay;      // 1 - lr * wd (AdamW) or 1
  double step_size;  // lr / (1 - beta1^t)
  double bc2_sqrt;   // sqrt(1 - beta2^t)
};

template <class T>
struct AdamConsts {
  T b1, b2, one_b1, one_b2, eps, wd, decay, neg_step_size, bc2;
  explicit AdamConsts(const AdamCoeffs& c)
      : b1(T(c.beta1)),
        b2(T(c.beta2)),
        one_b1(T(1 - c.beta1)),
        one_b2(T(1 - c.beta2)),
        eps(T(c.eps)),
        wd(T(c.wd)),
        decay(T(c.decay)),
        neg_step_size(T(-c.step_size)),
        bc2(T(c.bc2_sqrt)) {}
};

// One element of the update. The AVX-512 path below performs exactly these IEEE operations in the same order,
// so every element rounds the same whichever path (or thread chunk) handles it.
template <class T, bool kL2, bool kDecoupled>
inline void adam_element(T& p, T g, T& m, T& v, const AdamConsts<T>& k) {
  T pi = p;
  if constexpr (kL2) g = std::fma(k.wd, pi, g);
  if constexpr (kDecoupled) pi *= k.decay;
  const T mi = std::fma(k.b1, m, k.one_b1 * g);
  const T vi = std::fma(k.b2, v, (k.one_b2 * g) * g);
  m = mi;
  v = vi;
  p = std::fma(k.neg_step_size, mi / (std::sqrt(vi) / k.bc2 + k.eps), pi);
}

// p, g, m, v [b, e) — a chunk of one parameter's flat data and moments.
template <class T, bool kL2, bool kDecoupled>
void adam_chunk(T* __restrict p, const T* __restrict g, T* __restrict m, T* __restrict v, int64_t b,
                int64_t e, const AdamConsts<T>& k) {
  for (int64_t i = b; i < e; ++i) adam_element<T, kL2, kDecoupled>(p[i], g[i], m[i], v[i], k);
}

#if defined(__AVX512F__)
// std::sqrt may set errno, which keeps the compiler from vectorizing the scalar loop: spell it out. The tail
// uses masked loads and stores, so all elements take this path.
template <bool kL2, bool kDecoupled>
void adam_chunk_f32(float* __restrict p, const float* __restrict g, float* __restrict m, float* __restrict v,
                    int64_t b, int64_t e, const AdamConsts<float>& k) {
  const __m512 b1 = _mm512_set1_ps(k.b1), b2 = _mm512_set1_ps(k.b2), one_b1 = _mm512_set1_ps(k.one_b1);
  const __m512 one_b2 = _mm512_set1_ps(k.one_b2), eps = _mm512_set1_ps(k.eps), wd = _mm512_set1_ps(k.wd);
  const __m512 decay = _mm512_set1_ps(k.decay), nss = _mm512_set1_ps(k.neg_step_size),
               bc2 = _mm512_set1_ps(k.bc2);
  for (int64_t i = b; i < e; i += 16) {
    const __mmask16 mask = e - i >= 16 ? __mmask16(0xffff) : __mmask16((1u << (e - i)) - 1);
    __m512 pi = _mm512_maskz_loadu_ps(mask, p + i), gi = _mm512_maskz_loadu_ps(mask, g + i);
    __m512 mi = _mm512_maskz_loadu_ps(mask, m + i), vi = _mm512_maskz_loadu_ps(mask, v + i);
    if constexpr (kL2) gi = _mm512_fmadd_ps(wd, pi, gi);
    if constexpr (kDecoupled) pi = _mm512_mul_ps(pi, decay);
    mi = _mm512_fmadd_ps(b1, mi, _mm512_mul_ps(one_b1, gi));
    vi = _mm512_fmadd_ps(b2, vi, _mm512_mul_ps(_mm512_mul_ps(one_b2, gi), gi));
    // (The mask form avoids GCC 12's false -Wmaybe-uninitialized on _mm512_sqrt_ps.)
    const __m512 denom =
        _mm512_add_ps(_mm512_div_ps(_mm512_mask_sqrt_ps(vi, __mmask16(0xffff), vi), bc2), eps);
    pi = _mm512_fmadd_ps(nss, _mm512_div_ps(mi, denom), pi);
    _mm512_mask_storeu_ps(m + i, mask, mi);
    _mm512_mask_storeu_ps(v + i, mask, vi);
    _mm512_mask_storeu_ps(p + i, mask, pi);
  }
}
#endif

// One parameter's flat data, gradient and moments, and its coefficients for this step.
struct AdamItem {
  void* p;
  Tensor grad;  // held, not just pointed at: a strided gradient's contiguous copy lives only here
  void *m, *v;
  int64_t n;
  AdamCoeffs c;
};

// Every parameter in one parallel region: the elements of all of them, end to end, are split once over the
// threads (one fork/join per step instead of one per tensor, and no barrier where a small tensor leaves a
// thread idle). Each element gets the same operations whichever thread takes it.
template <bool kL2, bool kDecoupled>
void adam_update_all(const std::vector<AdamItem>& items, int64_t total) {
  parallel_for(total, total * 12, [&](int64_t b, int64_t e) {
    int64_t base = 0;
    for (const AdamItem& it : items) {
      const int64_t lo = std::max(b, base) - base, hi = std::min(e, base + it.n) - base;
      base += it.n;
      if (lo >= hi) continue;
      WM_DISPATCH(it.grad.dtype(), T, {  // the parameter's dtype (grad_of checks)
        const AdamConsts<T> k(it.c);
        T* p = static_cast<T*>(it.p);
        const T* g = it.grad.data<T>();
        T *m = static_cast<T*>(it.m), *v = static_cast<T*>(it.v);
#if defined(__AVX512F__)
        if constexpr (std::is_same_v<T, float>)
          adam_chunk_f32<kL2, kDecoupled>(p, g, m, v, lo, hi, k);
        else
#endif
          adam_chunk<T, kL2, kDecoupled>(p, g, m, v, lo, hi, k);
      });
      if (base >= e) break;
    }
  });
}

}  // namespace

namespace detail {

void AdamBase::step() {
  thread_local std::vector<AdamItem> items;  // reused: no allocation per step once warm
  items.clear();
  int64_t total = 0;
  for (size_t i = 0; i < params_.size(); ++i) {
    Tensor g = grad_of(i);
    if (!g.defined()) continue;
    Slot& s = slot(i);
    const int64_t t = ++s.steps;
    AdamCoeffs c;
    c.beta1 = opt_.beta1, c.beta2 = opt_.beta2, c.eps = opt_.eps;
    c.wd = decoupled_ ? 0.0 : opt_.weight_decay;
    c.decay = decoupled_ ? 1.0 - lr_ * opt_.weight_decay : 1.0;
    c.step_size = lr_ / (1.0 - std::pow(opt_.beta1, double(t)));
    c.bc2_sqrt = std::sqrt(1.0 - std::pow(opt_.beta2, double(t)));
    const Tensor& p = params_[i].param;
    items.push_back(
        {p.raw_data(), std::move(g), s.buffers[0].raw_data(), s.buffers[1].raw_data(), p.numel(), c});
    total += p.numel();
  }
  with_flag(!decoupled_ && opt_.weight_decay != 0, [&](auto l2) {
    with_flag(decoupled_ && opt_.weight_decay != 0,
              [&](auto dec) { adam_update_all<decltype(l2)::value, decltype(dec)::value>(items, total); });
  });
  items.clear();  // releases the gradient copies
  ++step_count_;
}

}  // namespace detail

Adam::Adam(std::vector<ParamRef> params, const AdamOptions& o)
    : AdamBase(std::move(params), AdamWOptions{o.lr, o.beta1, o.beta2, o.eps, o.weight_decay}, false,
               "Adam") {}

AdamW::AdamW(std::vector<ParamRef> params, const AdamWOptions& o)
    : AdamBase(std::move(params), o, true, "AdamW") {}

// ---------------------------------------------------------------------------------------------- clipping

namespace {

// Elements per partial sum of clip_grad_norm; fixed so the summation order never depends on the thread count.
constexpr int64_t kNormBlock = 16384;

template <class T>
double sum_squares_serial(const T* __restrict x, int64_t n) {
  double s = 0;
#pragma omp simd reduction(+ : s)
  for (int64_t i = 0; i < n; ++i) s += double(x[i]) * double(x[i]);
  return s;
}

// Sum of squares in double over fixed blocks, combined in block order: the result depends only on the data.
template <class T>
double sum_squares(const T* x, int64_t n) {
  const int64_t blocks = (n + kNormBlock - 1) / kNormBlock;
  if (blocks <= 1) return sum_squares_serial(x, n);
  thread_local std::vector<double> partial;  // reused across calls: no per-step allocation once warm
  partial.resize(size_t(blocks));
  double* part = partial.data();
  parallel_for(blocks, n, [x, n, part](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      const int64_t lo = blk * kNormBlock;
      part[blk] = sum_squares_serial(x + lo, std::min(n - lo, kNormBlock));
    }
  });
  double s = 0;
  for (int64_t blk = 0; blk < blocks; ++blk) s += part[blk];
  return s;
}

}  // namespace

double clip_grad_norm(const std::vector<ParamRef>& params, double max_norm, bool error_if_nonfinite) {
  if (!(max_norm >= 0))
    throw std::invalid_argument("clip_grad_norm: max_norm must be non-negative, got " +
                                std::to_string(max_norm));
  double total = 0;
  const std::string* first_bad = nullptr;
  for (const ParamRef& p : params) {
    Tensor g = p.param.grad();
    if (!g.defined()) continue;
    if (!g.is_contiguous()) {
      NoGradGuard ng;
      g = g.contiguous();
    }
    double s = 0;
    WM_DISPATCH(g.dtype(), T, s = sum_squares(g.data<T>(), g.numel()));
    if (!std::isfinite(s) && !first_bad) first_bad = &p.name;
    total += s;
  }
  const double norm = std::sqrt(total);
  if (!std::isfinite(norm)) {
    if (error_if_nonfinite)
      throw std::runtime_error(
          "clip_grad_norm: the total gradient norm is " + std::to_string(norm) +
          (first_bad ? "; first non-finite gradient: parameter " + squote(*first_bad) : ""));
    return norm;
  }
  const double coef = max_norm / (norm + 1e-6);
  if (coef >= 1) return norm;
  for (const ParamRef& p : params) {
    Tensor g = p.param.grad();
    if (!g.defined()) continue;
    WM_DISPATCH(g.dtype(), T, {
      T* d = g.data<T>();
      const T k = T(coef);
      if (g.is_contiguous()) {
        const int64_t n = g.numel();
        parallel_for(n, n, [&](int64_t b, int64_t e) {
          WM_SIMD
          for (int64_t i = b; i < e; ++i) d[i] *= k;
        });
      } else {
        strided_for_each<1>(g.shape(), {g.strides()}, false,
                            [&](const std::array<int64_t, 1>& o) { d[o[0]] *= k; });
      }
    });
  }
  return norm;
}

}  // namespace wm
