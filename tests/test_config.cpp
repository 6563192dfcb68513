#include <gtest/gtest.h>

#include "core/config.h"

using namespace wm;

namespace {
std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const ConfigError& e) {
    return e.what();
  }
  return "";
}
}  // namespace

TEST(Config, ReadsValuesAndDefaults) {
  ConfigReader r = ConfigReader::from_string(R"({"a": 1.5, "n": 3, "flag": true, "name": "x",
                                                 "v": [1, 2, 3], "sub": {"k": 2}})",
                                             "test.json");
  EXPECT_DOUBLE_EQ(r.number("a"), 1.5);
  EXPECT_EQ(r.integer("n"), 3);
  EXPECT_TRUE(r.boolean("flag"));
  EXPECT_EQ(r.string("name"), "x");
  EXPECT_EQ(r.numbers("v", 3), (std::vector<double>{1, 2, 3}));
  EXPECT_DOUBLE_EQ(r.number("absent", 7.0), 7.0);
  ConfigReader sub = r.child("sub");
  EXPECT_EQ(sub.integer("k"), 2);
  sub.finish();
  r.finish();
}

TEST(Config, ErrorsNameFileAndKey) {
  auto r = ConfigReader::from_string(R"({"cam": {"fx": "abc", "fxx": 1}, "typo": 1})", "cfg.json");
  ConfigReader cam = r.child("cam");
  std::string e = error_of([&] { cam.number("fx"); });
  EXPECT_NE(e.find("cfg.json"), std::string::npos) << e;
  EXPECT_NE(e.find("'cam.fx'"), std::string::npos) << e;
  EXPECT_NE(e.find("expected a number"), std::string::npos) << e;
  e = error_of([&] { cam.finish(); });
  EXPECT_NE(e.find("unknown key 'cam.fxx'"), std::string::npos) << e;
  e = error_of([&] { r.finish(); });
  EXPECT_NE(e.find("'typo'"), std::string::npos) << e;
  e = error_of([&] { r.number("missing"); });
  EXPECT_NE(e.find("'missing': missing"), std::string::npos) << e;
}

TEST(Config, RangesChoicesAndMalformedInput) {
  auto r = ConfigReader::from_string(R"({"fps": 500, "mode": "fast", "n": 1.5, "v": [1, 2]})", "c.json");
  EXPECT_NE(error_of([&] { r.number_in("fps", 1, 100); }).find("outside the allowed range"),
            std::string::npos);
  EXPECT_NE(error_of([&] { r.choice("mode", {"slow", "exact"}); }).find("not one of"), std::string::npos);
  EXPECT_NE(error_of([&] { r.integer("n"); }).find("expected an integer"), std::string::npos);
  EXPECT_NE(error_of([&] { r.numbers("v", 3); }).find("expected 3 numbers"), std::string::npos);
  EXPECT_NE(
      error_of([] { ConfigReader::from_string("{\"a\": ", "bad.json"); }).find("bad.json: malformed JSON"),
      std::string::npos);
  EXPECT_NE(error_of([] { ConfigReader::from_file("/nonexistent/x.json"); }).find("cannot open"),
            std::string::npos);
  EXPECT_NE(error_of([] { ConfigReader::from_string("[1]", "arr.json"); }).find("must be a JSON object"),
            std::string::npos);
}
