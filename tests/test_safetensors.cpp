#include <gtest/gtest.h>
#include <unistd.h>

#include <bit>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <sstream>

#if defined(__F16C__)
#include <immintrin.h>
#endif

#include "core/safetensors.h"

using namespace wm;
namespace fs = std::filesystem;

namespace {

class Safetensors : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/wm_safetensors_XXXXXX";
    ASSERT_NE(::mkdtemp(tmpl), nullptr);
    dir_ = tmpl;
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string path(const std::string& name) const { return dir_ + "/" + name; }

  std::string dir_;
};

std::string read_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

void write_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary);
  out.write(bytes.data(), std::streamsize(bytes.size()));
}

// A safetensors file from a header and a data buffer (the header is not padded: readers must not care).
std::string file_bytes(const std::string& header, const std::string& data) {
  std::string s(8, '\0');
  for (int i = 0; i < 8; ++i) s[i] = char(uint64_t(header.size()) >> (8 * i));
  return s + header + data;
}

template <class T>
std::string raw(const std::vector<T>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
}

std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "<no exception>";
}

#define EXPECT_CONTAINS(haystack, needle) \
  EXPECT_NE(std::string(haystack).find(needle), std::string::npos) << "message: " << (haystack)

}  // namespace

// ---------------------------------------------------------------------------------------------- round trips

TEST_F(Safetensors, RoundTripF32F64WithMetadata) {
  Rng rng(3);
  Tensor a = Tensor::randn({4, 3}, rng);
  Tensor b = Tensor::randn({2, 1, 5}, rng, DType::F64);
  Tensor s = Tensor::scalar(-7.25);
  Tensor z = Tensor::zeros({0, 3});
  Tensor m = Tensor::randn({3, 5}, rng);
  Tensor mt = m.transpose(0, 1);  // non-contiguous (5,3): written in logical order
  ASSERT_FALSE(mt.is_contiguous());
  std::map<std::string, std::string> meta = {{"format", "wmvs"}, {"step", "1234"}, {"note", "ünïcode \"q\""}};
  save_safetensors(path("x.safetensors"), {{"enc.a", a}, {"b", b}, {"s", s}, {"z", z}, {"mt", mt}}, meta);

  SafetensorsFile f = load_safetensors(path("x.safetensors"));
  EXPECT_EQ(f.metadata, meta);
  ASSERT_EQ(f.tensors.size(), 5u);
  const char* order[] = {"enc.a", "b", "s", "z", "mt"};
  for (int i = 0; i < 5; ++i) EXPECT_EQ(f.tensors[i].name, order[i]);
  EXPECT_EQ(f.get("enc.a").dtype(), DType::F32);
  EXPECT_EQ(f.get("b").dtype(), DType::F64);
  EXPECT_EQ(f.stored_dtype("b"), "F64");
  EXPECT_EQ(f.get("enc.a").to_vector(), a.to_vector());
  EXPECT_EQ(f.get("b").to_vector(), b.to_vector());
  EXPECT_EQ(f.get("b").shape(), (Shape{2, 1, 5}));
  EXPECT_EQ(f.get("s").shape(), Shape{});
  EXPECT_EQ(f.get("s").item(), -7.25);
  EXPECT_EQ(f.get("z").shape(), (Shape{0, 3}));
  EXPECT_EQ(f.get("mt").shape(), (Shape{5, 3}));
  EXPECT_EQ(f.get("mt").to_vector(), mt.to_vector());
  EXPECT_TRUE(f.has("mt"));
  EXPECT_FALSE(f.has("nope"));
  std::string msg = error_of([&] { f.get("nope"); });
  EXPECT_CONTAINS(msg, path("x.safetensors"));
  EXPECT_CONTAINS(msg, "'nope'");
  // Packed without gaps: file = 8 + header + 12*4 + 10*8 + 4 + 0 + 15*4 bytes, data 8-byte aligned.
  uint64_t header_len = 0;
  std::string bytes = read_bytes(path("x.safetensors"));
  std::memcpy(&header_len, bytes.data(), 8);
  EXPECT_EQ(header_len % 8, 0u);
  EXPECT_EQ(bytes.size(), 8 + header_len + 48 + 80 + 4 + 60);
}

TEST_F(Safetensors, GoldenBytesMatchTheHuggingFaceLayout) {
  save_safetensors(path("g.safetensors"),
                   {{"a", Tensor::from_vector({1.0, 2.0}, {2})}, {"b", Tensor::scalar(-0.5, DType::F64)}},
                   {{"format", "pt"}});
  // 138 bytes of JSON padded with 6 spaces to 144 = 0x90, then F32 1.0, 2.0 and F64 -0.5 little-endian.
  const std::string header =
      R"({"__metadata__":{"format":"pt"},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
      R"("b":{"dtype":"F64","shape":[],"data_offsets":[8,16]}}      )";
  ASSERT_EQ(header.size(), 144u);
  const std::string golden = std::string("\x90\0\0\0\0\0\0\0", 8) + header +
                             std::string("\x00\x00\x80\x3f\x00\x00\x00\x40", 8) +
                             std::string("\x00\x00\x00\x00\x00\x00\xe0\xbf", 8);
  EXPECT_EQ(read_bytes(path("g.safetensors")), golden);

  // The same bytes written by hand load back; without metadata there is no "__metadata__" key.
  write_bytes(path("h.safetensors"), golden);
  SafetensorsFile f = load_safetensors(path("h.safetensors"));
  EXPECT_EQ(f.metadata.at("format"), "pt");
  EXPECT_EQ(f.get("a").to_vector(), (std::vector<double>{1.0, 2.0}));
  EXPECT_EQ(f.get("b").item(), -0.5);
  save_safetensors(path("n.safetensors"), {{"a", Tensor::from_vector({1.0, 2.0}, {2})}});
  std::string n = read_bytes(path("n.safetensors"));
  EXPECT_EQ(n.substr(8, 56), R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}  )");
}

// ---------------------------------------------------------------------------------------------- half floats

TEST(HalfFloat, KnownValues) {
  EXPECT_EQ(half_to_float(0x3c00), 1.0f);
  EXPECT_EQ(half_to_float(0xc000), -2.0f);
  EXPECT_EQ(half_to_float(0x7bff), 65504.0f);                  // largest finite
  EXPECT_EQ(half_to_float(0x0400), std::ldexp(1.0f, -14));     // smallest normal
  EXPECT_EQ(half_to_float(0x0001), std::ldexp(1.0f, -24));     // smallest subnormal
  EXPECT_EQ(half_to_float(0x03ff), std::ldexp(1023.0f, -24));  // largest subnormal
  EXPECT_EQ(half_to_float(0x8001), -std::ldexp(1.0f, -24));
  EXPECT_EQ(half_to_float(0x3555), 0.333251953125f);
  EXPECT_EQ(half_to_float(0x7c00), std::numeric_limits<float>::infinity());
  EXPECT_EQ(half_to_float(0xfc00), -std::numeric_limits<float>::infinity());
  EXPECT_TRUE(std::isnan(half_to_float(0x7e00)));
  EXPECT_TRUE(std::isnan(half_to_float(0x7c01)));
  EXPECT_TRUE(std::signbit(half_to_float(0x8000)) && half_to_float(0x8000) == 0.0f);

  EXPECT_EQ(bf16_to_float(0x3f80), 1.0f);
  EXPECT_EQ(bf16_to_float(0xc040), -3.0f);
  EXPECT_EQ(bf16_to_float(0x4049), 3.140625f);
  EXPECT_EQ(bf16_to_float(0x0001), std::ldexp(1.0f, -133));  // bf16 subnormal
  EXPECT_EQ(bf16_to_float(0x7f80), std::numeric_limits<float>::infinity());
  EXPECT_TRUE(std::isnan(bf16_to_float(0x7fc0)));
}

TEST(HalfFloat, AllHalfValuesDecodeExactly) {
  for (uint32_t h = 0; h < 65536; ++h) {
    const int s = h >> 15, e = (h >> 10) & 31, m = h & 1023;
    const float got = half_to_float(uint16_t(h));
    if (e == 31) {
      EXPECT_TRUE(m ? std::isnan(got) : std::isinf(got)) << h;
      continue;
    }
    double ref = e == 0 ? std::ldexp(double(m), -24) : std::ldexp(1.0 + m / 1024.0, e - 15);
    if (s) ref = -ref;
    ASSERT_EQ(double(got), ref) << "half 0x" << std::hex << h;
    ASSERT_EQ(std::signbit(got), bool(s)) << h;
    // Narrowing back is the identity on every non-NaN half.
    ASSERT_EQ(float_to_half(got), h) << "half 0x" << std::hex << h;
#if defined(__F16C__)
    ASSERT_EQ(std::bit_cast<uint32_t>(got), std::bit_cast<uint32_t>(_cvtsh_ss(uint16_t(h)))) << h;
#endif
  }
}

TEST(HalfFloat, NarrowingRoundsToNearestEven) {
  EXPECT_EQ(float_to_half(1.0f + std::ldexp(1.0f, -11)), 0x3c00);      // tie -> even (1.0)
  EXPECT_EQ(float_to_half(1.0f + 3 * std::ldexp(1.0f, -11)), 0x3c02);  // tie -> even (1 + 2^-9)
  EXPECT_EQ(float_to_half(65519.0f), 0x7bff);
  EXPECT_EQ(float_to_half(65520.0f), 0x7c00);               // tie above the largest finite rounds to inf
  EXPECT_EQ(float_to_half(std::ldexp(1.0f, -25)), 0x0000);  // tie between 0 and the smallest subnormal
  EXPECT_EQ(float_to_half(std::ldexp(1.5f, -25)), 0x0001);
  EXPECT_EQ(float_to_half(-1e-30f), 0x8000);
  EXPECT_EQ(float_to_half(std::numeric_limits<float>::quiet_NaN()) & 0x7e00, 0x7e00);
  EXPECT_EQ(float_to_bf16(1.0f + std::ldexp(1.0f, -8)), 0x3f80);  // tie -> even
  EXPECT_EQ(float_to_bf16(1.0f + 3 * std::ldexp(1.0f, -8)), 0x3f82);
  EXPECT_EQ(float_to_bf16(3.14159265f), 0x4049);
#if defined(__F16C__)
  Rng rng(11);
  for (int i = 0; i < 200000; ++i) {
    float f = std::bit_cast<float>(uint32_t(rng.next_u64()));
    if (std::isnan(f)) continue;
    ASSERT_EQ(float_to_half(f), _cvtss_sh(f, _MM_FROUND_TO_NEAREST_INT)) << f;
  }
#endif
}

TEST_F(Safetensors, DecodesF16BF16AndIntegers) {
  std::vector<uint16_t> h = {0x3c00, 0xc000, 0x0001, 0x7c00, 0x7e00, 0x3555};
  std::vector<uint16_t> bf = {0x3f80, 0xc040, 0x4049, 0xff80};
  std::vector<int64_t> ints = {-3, 0, int64_t(1) << 40};
  std::vector<uint8_t> flags = {1, 0};
  std::string data = raw(h) + raw(bf) + raw(ints) + raw(flags);
  write_bytes(path("half.safetensors"),
              file_bytes(R"({"h":{"dtype":"F16","shape":[2,3],"data_offsets":[0,12]},)"
                         R"("bf":{"dtype":"BF16","shape":[4],"data_offsets":[12,20]},)"
                         R"("i":{"dtype":"I64","shape":[3],"data_offsets":[20,44]},)"
                         R"("f":{"dtype":"BOOL","shape":[2],"data_offsets":[44,46]}})",
                         data));
  SafetensorsFile f = load_safetensors(path("half.safetensors"));
  const Tensor& th = f.get("h");
  EXPECT_EQ(th.dtype(), DType::F32);
  EXPECT_EQ(th.shape(), (Shape{2, 3}));
  EXPECT_EQ(f.stored_dtype("h"), "F16");
  std::vector<float> v = th.to_floats();
  EXPECT_EQ(v[0], 1.0f);
  EXPECT_EQ(v[1], -2.0f);
  EXPECT_EQ(v[2], std::ldexp(1.0f, -24));
  EXPECT_TRUE(std::isinf(v[3]));
  EXPECT_TRUE(std::isnan(v[4]));
  EXPECT_EQ(v[5], 0.333251953125f);
  EXPECT_EQ(f.get("bf").to_vector(), (std::vector<double>{1.0, -3.0, 3.140625, -INFINITY}));
  EXPECT_EQ(f.get("i").dtype(), DType::F64);
  EXPECT_EQ(f.get("i").to_vector(), (std::vector<double>{-3.0, 0.0, 1099511627776.0}));
  EXPECT_EQ(f.get("f").to_vector(), (std::vector<double>{1.0, 0.0}));
}

// ---------------------------------------------------------------------------------------------- corrupt
// files

TEST_F(Safetensors, CorruptFilesNameTheFileAndTheProblem) {
  const std::string good_header = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
  const std::string good_data = raw(std::vector<float>{1.0f, 2.0f});
  struct Case {
    const char* name;
    std::string bytes;
    const char* expect;
  };
  std::string long_len = file_bytes(good_header, good_data);
  long_len[0] = char(0xff), long_len[1] = char(0x10);
  std::string truncated = file_bytes(good_header, good_data);
  truncated.resize(truncated.size() - 3);
  std::vector<Case> cases = {
      {"short", "\x05\0\0\0\0", "too short"},
      {"empty", "", "too short"},
      {"longlen", long_len, "header length 4351 exceeds the file size"},
      {"json", file_bytes(R"({"a":{"dtype":"F32",)", good_data), "malformed JSON"},
      {"notobj", file_bytes(R"([1,2])", good_data), "malformed JSON"},
      {"dtype", file_bytes(R"({"a":{"dtype":"F99","shape":[2],"data_offsets":[0,8]}})", good_data),
       "tensor 'a': unknown dtype 'F99'"},
      {"f8", file_bytes(R"({"a":{"dtype":"F8_E4M3","shape":[8],"data_offsets":[0,8]}})", good_data),
       "F8_E4M3 is not supported"},
      {"mismatch", file_bytes(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}})", good_data),
       "tensor 'a': data_offsets [0,8] hold 8 bytes, but shape (3,) of F32 needs 12"},
      {"overlap",
       file_bytes(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                  R"("b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
                  good_data + good_data),
       "tensors 'a' [0,8] and 'b' [4,12] overlap"},
      {"outside", file_bytes(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[8,16]}})", good_data),
       "tensor 'a': data_offsets [8,16] extend past the end of the data buffer (8 bytes"},
      {"truncated", truncated, "extend past the end of the data buffer (5 bytes; file truncated?)"},
      {"reversed", file_bytes(R"({"a":{"dtype":"F32","shape":[0],"data_offsets":[8,0]}})", good_data),
       "end before they begin"},
      {"negshape", file_bytes(R"({"a":{"dtype":"F32","shape":[-2],"data_offsets":[0,8]}})", good_data),
       "not a non-negative integer"},
      {"nooffsets", file_bytes(R"({"a":{"dtype":"F32","shape":[2]}})", good_data),
       "missing \"data_offsets\""},
      {"duplicate",
       file_bytes(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                  R"("a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})",
                  good_data),
       "duplicate key 'a'"},
      {"meta",
       file_bytes(R"({"__metadata__":{"k":3},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})",
                  good_data),
       "__metadata__ value for 'k' is not a string"},
  };
  for (const Case& c : cases) {
    const std::string p = path(std::string(c.name) + ".safetensors");
    write_bytes(p, c.bytes);
    std::string msg = error_of([&] { load_safetensors(p); });
    EXPECT_EQ(msg.rfind(p + ": ", 0), 0u) << c.name << ": " << msg;
    EXPECT_CONTAINS(msg, c.expect);
  }
  std::string msg = error_of([&] { load_safetensors(path("missing.safetensors")); });
  EXPECT_CONTAINS(msg, path("missing.safetensors") + ": cannot open: No such file or directory");
  // Zero-size tensors next to others are not overlaps, and trailing header spaces are fine.
  write_bytes(path("zero.safetensors"),
              file_bytes(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                         R"("e":{"dtype":"F32","shape":[0,4],"data_offsets":[8,8]},)"
                         R"("f":{"dtype":"F64","shape":[0],"data_offsets":[0,0]}}   )",
                         good_data));
  SafetensorsFile z = load_safetensors(path("zero.safetensors"));
  EXPECT_EQ(z.get("e").shape(), (Shape{0, 4}));
  EXPECT_EQ(z.tensors.front().name, "f");  // data-buffer order
}

// ---------------------------------------------------------------------------------------------- atomic write

TEST_F(Safetensors, FailedWriteLeavesExistingFileIntact) {
  const std::string p = path("ckpt.safetensors");
  save_safetensors(p, {{"w", Tensor::from_vector({1, 2, 3}, {3})}});
  const std::string before = read_bytes(p);
  const std::string tmp = p + ".tmp." + std::to_string(::getpid());
  Tensor big = Tensor::ones({1 << 16});

  // Bad input is rejected before the disk is touched.
  EXPECT_THROW(save_safetensors(p, {{"w", big}, {std::string("bad\xff\xfe"), big}}), std::invalid_argument);
  EXPECT_THROW(save_safetensors(p, {{"w", big}, {"w", big}}), std::invalid_argument);
  EXPECT_THROW(save_safetensors(p, {{"__metadata__", big}}), std::invalid_argument);
  EXPECT_THROW(save_safetensors(p, {{"w", Tensor()}}), std::invalid_argument);
  EXPECT_EQ(read_bytes(p), before);

  // The temporary file cannot be created (a directory is in the way).
  fs::create_directory(tmp);
  std::string msg = error_of([&] { save_safetensors(p, {{"w", big}}); });
  EXPECT_CONTAINS(msg, p);
  EXPECT_CONTAINS(msg, "cannot create temporary file");
  EXPECT_EQ(read_bytes(p), before);
  fs::remove(tmp);

  // The disk fills up half-way through the data: the temporary is a link to /dev/full.
  if (fs::exists("/dev/full")) {
    fs::create_symlink("/dev/full", tmp);
    msg = error_of([&] { save_safetensors(p, {{"w", big}}); });
    EXPECT_CONTAINS(msg, p);
    EXPECT_CONTAINS(msg, "existing file left untouched");
    EXPECT_EQ(read_bytes(p), before);
    EXPECT_FALSE(fs::exists(fs::symlink_status(tmp)));  // cleaned up
  }

  // A successful overwrite replaces the file whole and leaves no temporary behind.
  save_safetensors(p, {{"w", big}});
  EXPECT_EQ(load_safetensors(p).get("w").numel(), 1 << 16);
  int entries = 0;
  for (const auto& e : fs::directory_iterator(dir_))
    entries += e.path().string().find(".tmp.") != std::string::npos;
  EXPECT_EQ(entries, 0);
}

// ---------------------------------------------------------------------------------------------- load_into

TEST_F(Safetensors, LoadIntoChecksNamesShapesAndDtypes) {
  Rng rng(5);
  Tensor w = Tensor::randn({4, 4}, rng), b = Tensor::randn({4}, rng), extra = Tensor::randn({2}, rng);
  const std::string p = path("weights.safetensors");
  save_safetensors(p, {{"enc.0.w", w}, {"enc.0.b", b}, {"extra", extra}});
  SafetensorsFile f = load_safetensors(p);

  Tensor tw = Tensor::zeros({4, 4}).set_requires_grad(), tb = Tensor::zeros({4});
  load_into(f, {{"enc.0.w", tw}, {"enc.0.b", tb}}, false, p);  // extras ignored when not strict
  EXPECT_EQ(tw.to_vector(), w.to_vector());
  EXPECT_EQ(tb.to_vector(), b.to_vector());

  std::string msg = error_of([&] { load_into(f, {{"enc.0.w", tw}, {"enc.0.b", tb}}, true, p); });
  EXPECT_EQ(msg, p + ": unexpected tensors: 'extra'");

  Tensor bad = Tensor::zeros({4, 3});
  msg = error_of([&] { load_into(f, {{"enc.0.w", bad}}, false, "weights.safetensors"); });
  EXPECT_EQ(msg, "weights.safetensors: tensor 'enc.0.w' has shape (4,4), expected (4,3)");

  Tensor fresh_b = Tensor::zeros({4});
  msg = error_of([&] {
    load_into(f, {{"enc.0.b", fresh_b}, {"enc.1.w", Tensor::zeros({4, 4})}, {"enc.0.w", bad}}, true, p);
  });
  EXPECT_CONTAINS(msg, "tensor 'enc.0.w' has shape (4,4), expected (4,3)");
  EXPECT_CONTAINS(msg, "missing tensors: 'enc.1.w'");
  EXPECT_CONTAINS(msg, "unexpected tensors: 'extra'");
  EXPECT_EQ(fresh_b.to_vector(), std::vector<double>(4, 0.0));  // nothing written on failure

  msg = error_of([&] { load_into(f, {{"enc.0.b", Tensor::zeros({4}, DType::F64)}}, false, p); });
  EXPECT_CONTAINS(msg, "tensor 'enc.0.b' loads as float32 (stored F32), expected float64");
  // An empty path_for_errors falls back to the file's own path.
  msg = error_of([&] { load_into(f, {{"nope", tb}}, false, ""); });
  EXPECT_EQ(msg, p + ": missing tensors: 'nope'");
}
