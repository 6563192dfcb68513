// The HDF5 raw dataset layer: write/read round trips, splits, crash-safe resume, error messages on
// malformed files, the folder importer, the Markdown summary, and an h5py cross-check of the layout.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <set>
#include <sstream>

#include "core/rng.h"
#include "data/dataset_info.h"
#include "data/hdf5_util.h"
#include "data/importer.h"
#include "data/raw_dataset.h"

namespace fs = std::filesystem;
using namespace wm::data;

namespace {

constexpr int kW = 64, kH = 48;

// Smooth noise (random 8x6 grid, bilinearly upsampled): textured, yet JPEG-friendly so the round-trip
// tolerance stays tight.
cv::Mat noise_rgb(uint64_t seed) {
  wm::Rng rng(seed);
  cv::Mat small(6, 8, CV_8UC3);
  for (int y = 0; y < small.rows; ++y)
    for (int x = 0; x < small.cols; ++x)
      for (int c = 0; c < 3; ++c) small.at<cv::Vec3b>(y, x)[c] = uint8_t(rng.below(256));
  cv::Mat big;
  cv::resize(small, big, cv::Size(kW, kH), 0, 0, cv::INTER_LINEAR);
  return big;
}
cv::Mat mask_img(uint64_t seed) {
  wm::Rng rng(seed);
  cv::Mat m(kH, kW, CV_8UC1, cv::Scalar(0));
  int x0 = int(rng.below(30)), y0 = int(rng.below(20));
  cv::rectangle(m, cv::Rect(x0, y0, 20, 15), cv::Scalar(255), cv::FILLED);
  m.at<uint8_t>(0, 0) = uint8_t(rng.below(256));  // a non-binary pixel: PNG must be exact, not thresholded
  return m;
}
cv::Mat depth_img(uint64_t seed) {
  wm::Rng rng(seed);
  cv::Mat d(kH, kW, CV_32FC1);
  for (int y = 0; y < kH; ++y)
    for (int x = 0; x < kW; ++x) d.at<float>(y, x) = float(rng.uniform(0.3, 1.5));
  d.at<float>(1, 1) = 0.0f;  // no depth
  return d;
}

// Trajectory k has T = 3 + k frames and endpoints whose displacement the summary test knows exactly:
// corner RMSE 400 + 50k px, translation 300 + 50k mm, rotation {20, 30, 40, 60}[k] deg about z.
TrajectoryRecord make_record(int k, bool with_gt) {
  const int T = 3 + k;
  wm::Rng rng(1000 + k);
  TrajectoryRecord r;
  r.goal_rgb = noise_rgb(10 * k + 1);
  r.initial_rgb = noise_rgb(10 * k + 2);
  for (int i = 0; i < T; ++i) {
    r.frames.push_back(noise_rgb(1000 * k + 100 + i));
    r.t.push_back(0.2 * i);
    r.dt.push_back(0.2);
    wm::data::Joints q, dq;
    for (int j = 0; j < 7; ++j) q[j] = rng.uniform(-3, 3), dq[j] = rng.uniform(-1, 1);
    r.q.push_back(q);
    r.dq.push_back(dq);
  }
  if (with_gt) {
    GroundTruth g;
    for (int j = 0; j < 7; ++j) g.goal_q[j] = rng.uniform(-3, 3), g.initial_q[j] = rng.uniform(-3, 3);
    const double scale = (400.0 + 50.0 * k) / 500.0;  // a uniform (3,4)*100*scale shift of every corner
    for (int c = 0; c < 4; ++c) {
      g.goal_tag_corners[2 * c] = 100 + 30 * c, g.goal_tag_corners[2 * c + 1] = 200 + 20 * c;
      g.initial_tag_corners[2 * c] = g.goal_tag_corners[2 * c] + 300 * scale;
      g.initial_tag_corners[2 * c + 1] = g.goal_tag_corners[2 * c + 1] + 400 * scale;
    }
    const double angle = std::array<double, 4>{20, 30, 40, 60}[k % 4] * M_PI / 180.0;
    g.goal_tcp_pose = {0.3, 0.0, 0.4, 1, 0, 0, 0};
    g.initial_tcp_pose = {0.3 + 0.3 + 0.05 * k, 0.0, 0.4, std::cos(angle / 2), 0, 0, std::sin(angle / 2)};
    for (int i = 0; i < T; ++i) {
      std::array<double, 8> c;
      for (auto& v : c) v = rng.uniform(0, 640);
      if (i == 1) c.fill(std::nan(""));  // tag out of view
      g.tag_corners.push_back(c);
      g.tcp_pose.push_back({rng.uniform(), rng.uniform(), rng.uniform(), 1, 0, 0, 0});
      g.masks.push_back(mask_img(500 * k + i));
    }
    g.goal_mask = mask_img(77 + k);
    g.initial_mask = mask_img(88 + k);
    g.goal_depth = depth_img(99 + k);
    g.initial_depth = depth_img(111 + k);
    r.ground_truth = std::move(g);
  }
  return r;
}

DatasetInfo make_info(int64_t n) {
  DatasetInfo info;
  info.source = "simulator";
  info.config_json = R"({"trajectories": 4, "seed": 7})";
  info.planned = n;
  info.frame_rate = 5.0;
  info.split = make_split(n, 7);
  return info;
}

template <class T>
bool same_numbers(const T& a, const T& b) {  // exact, NaN equal to NaN
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i)
    if (!(a[i] == b[i] || (std::isnan(double(a[i])) && std::isnan(double(b[i]))))) return false;
  return true;
}
template <class T, size_t N>
bool same_rows(const std::vector<std::array<T, N>>& a, const std::vector<std::array<T, N>>& b) {
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i)
    if (!same_numbers(a[i], b[i])) return false;
  return true;
}
bool identical(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() && cv::norm(a, b, cv::NORM_INF) == 0;
}
// JPEG at quality 95 on smooth content: small mean and bounded worst-case error.
void expect_jpeg_close(const cv::Mat& got, const cv::Mat& want, const std::string& what) {
  ASSERT_EQ(got.type(), CV_8UC3) << what;
  ASSERT_EQ(got.size(), want.size()) << what;
  cv::Mat diff;
  cv::absdiff(got, want, diff);
  double mean = cv::mean(diff.reshape(1))[0], mx = cv::norm(diff.reshape(1), cv::NORM_INF);
  EXPECT_LT(mean, 3.0) << what;
  EXPECT_LT(mx, 40.0) << what;
}

std::string throw_message(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "<no exception>";
}

std::string read_all(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

class RawDataset : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("wmvs_raw_" + std::to_string(::getpid()) + "_" +
                                        ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string file(const std::string& name) const { return (dir_ / name).string(); }
  // Writes trajectories 0..n-1 of make_record straight through.
  std::vector<TrajectoryRecord> write_sim(const std::string& path, int n, bool with_gt = true) const {
    std::vector<TrajectoryRecord> recs;
    auto w = RawDatasetWriter::create(path, make_info(n));
    for (int k = 0; k < n; ++k) {
      recs.push_back(make_record(k, with_gt));
      w->append(recs.back());
      EXPECT_EQ(w->completed(), k + 1);
    }
    w->close();
    return recs;
  }
  fs::path dir_;
};

void expect_same_content(const RawDatasetReader& a, const RawDatasetReader& b) {
  ASSERT_EQ(a.size(), b.size());
  EXPECT_EQ(a.info().source, b.info().source);
  EXPECT_EQ(a.info().config_json, b.info().config_json);
  EXPECT_EQ(a.info().split.train, b.info().split.train);
  EXPECT_EQ(a.info().split.val, b.info().split.val);
  EXPECT_EQ(a.info().split.test, b.info().split.test);
  for (int64_t i = 0; i < a.size(); ++i) {
    TrajectoryRecord x = a.read(i, true), y = b.read(i, true);
    EXPECT_TRUE(same_numbers(x.t, y.t) && same_numbers(x.dt, y.dt) && same_rows(x.q, y.q) &&
                same_rows(x.dq, y.dq))
        << "trajectory " << i;
    EXPECT_TRUE(identical(x.goal_rgb, y.goal_rgb) && identical(x.initial_rgb, y.initial_rgb)) << i;
    ASSERT_EQ(x.frames.size(), y.frames.size());
    for (size_t f = 0; f < x.frames.size(); ++f)
      EXPECT_TRUE(identical(x.frames[f], y.frames[f])) << i << "/" << f;
    ASSERT_EQ(x.ground_truth.has_value(), y.ground_truth.has_value());
    if (x.ground_truth) {
      EXPECT_TRUE(same_rows(x.ground_truth->tag_corners, y.ground_truth->tag_corners));
      EXPECT_TRUE(identical(x.ground_truth->goal_depth, y.ground_truth->goal_depth));
    }
  }
}

}  // namespace

TEST(RawDatasetSplit, SizesDisjointCoveringDeterministic) {
  Split s = make_split(1000, 42);
  EXPECT_EQ(s.train.size(), 700u);
  EXPECT_EQ(s.val.size(), 150u);
  EXPECT_EQ(s.test.size(), 150u);
  EXPECT_EQ(s.seed, 42u);
  std::set<int64_t> all;
  for (auto* v : {&s.train, &s.val, &s.test}) all.insert(v->begin(), v->end());
  EXPECT_EQ(all.size(), 1000u);  // disjoint and covering
  EXPECT_EQ(*all.begin(), 0);
  EXPECT_EQ(*all.rbegin(), 999);
  Split again = make_split(1000, 42), other = make_split(1000, 43);
  EXPECT_EQ(again.train, s.train);
  EXPECT_EQ(again.val, s.val);
  EXPECT_EQ(again.test, s.test);
  EXPECT_NE(other.train, s.train);
  EXPECT_NE(other.test, s.test);
  Split small = make_split(4, 1);  // round(2.8) = 3, round(0.6) = 1, rest 0
  EXPECT_EQ(small.train.size() + small.val.size() + small.test.size(), 4u);
  EXPECT_EQ(small.train.size(), 3u);
  EXPECT_EQ(small.val.size(), 1u);
  EXPECT_TRUE(make_split(0, 1).train.empty());
  EXPECT_THROW(make_split(10, 1, 0.9, 0.2), std::invalid_argument);
}

TEST_F(RawDataset, RoundTripWithGroundTruth) {
  const std::string path = file("sim.h5");
  auto recs = write_sim(path, 4);
  auto rd = RawDatasetReader::open(path);
  EXPECT_EQ(rd->path(), path);
  ASSERT_EQ(rd->size(), 4);
  const DatasetInfo& info = rd->info();
  EXPECT_EQ(info.format, "wmvs-raw");
  EXPECT_EQ(info.version, 1);
  EXPECT_EQ(info.source, "simulator");
  EXPECT_EQ(info.config_json, make_info(4).config_json);
  EXPECT_EQ(info.planned, 4);
  EXPECT_EQ(info.frame_rate, 5.0);
  EXPECT_EQ(info.split.train, make_split(4, 7).train);
  EXPECT_EQ(info.split.seed, 7u);
  for (int k = 0; k < 4; ++k) {
    const TrajectoryRecord& w = recs[k];
    EXPECT_EQ(rd->frame_count(k), 3 + k);
    EXPECT_TRUE(rd->has_ground_truth(k));
    TrajectoryRecord r = rd->read(k, true);
    EXPECT_TRUE(same_numbers(r.t, w.t));
    EXPECT_TRUE(same_numbers(r.dt, w.dt));
    EXPECT_TRUE(same_rows(r.q, w.q));
    EXPECT_TRUE(same_rows(r.dq, w.dq));
    expect_jpeg_close(r.goal_rgb, w.goal_rgb, "goal_rgb");
    expect_jpeg_close(r.initial_rgb, w.initial_rgb, "initial_rgb");
    ASSERT_EQ(r.frames.size(), w.frames.size());
    for (size_t i = 0; i < r.frames.size(); ++i) expect_jpeg_close(r.frames[i], w.frames[i], "frame");
    ASSERT_TRUE(r.ground_truth.has_value());
    const GroundTruth &g = *r.ground_truth, &wg = *w.ground_truth;
    EXPECT_TRUE(same_numbers(g.goal_q, wg.goal_q) && same_numbers(g.initial_q, wg.initial_q));
    EXPECT_TRUE(same_numbers(g.goal_tag_corners, wg.goal_tag_corners));
    EXPECT_TRUE(same_numbers(g.initial_tag_corners, wg.initial_tag_corners));
    EXPECT_TRUE(same_rows(g.tag_corners, wg.tag_corners));
    EXPECT_TRUE(std::isnan(g.tag_corners[1][0]));
    EXPECT_TRUE(same_numbers(g.goal_tcp_pose, wg.goal_tcp_pose));
    EXPECT_TRUE(same_numbers(g.initial_tcp_pose, wg.initial_tcp_pose));
    EXPECT_TRUE(same_rows(g.tcp_pose, wg.tcp_pose));
    EXPECT_TRUE(identical(g.goal_mask, wg.goal_mask));
    EXPECT_TRUE(identical(g.initial_mask, wg.initial_mask));
    ASSERT_EQ(g.masks.size(), wg.masks.size());
    for (size_t i = 0; i < g.masks.size(); ++i) EXPECT_TRUE(identical(g.masks[i], wg.masks[i]));
    for (auto [got, want] :
         {std::pair{&g.goal_depth, &wg.goal_depth}, std::pair{&g.initial_depth, &wg.initial_depth}}) {
      ASSERT_EQ(got->type(), CV_32FC1);
      EXPECT_LE(cv::norm(*got, *want, cv::NORM_INF), 0.0005 + 1e-6);  // millimetre quantization
      EXPECT_EQ(got->at<float>(1, 1), 0.0f);
    }
    // Without ground truth requested, none is returned; metadata-only reads skip images.
    EXPECT_FALSE(rd->read(k, false).ground_truth.has_value());
    ReadOptions meta;
    meta.images = false;
    meta.ground_truth = true;
    meta.ground_truth_images = false;
    TrajectoryRecord m = rd->read(k, meta);
    EXPECT_TRUE(m.frames.empty() && m.goal_rgb.empty());
    EXPECT_TRUE(same_rows(m.q, w.q));
    ASSERT_TRUE(m.ground_truth.has_value());
    EXPECT_TRUE(m.ground_truth->masks.empty());
    EXPECT_TRUE(same_numbers(m.ground_truth->goal_tcp_pose, wg.goal_tcp_pose));
  }
  EXPECT_THROW(rd->read(4), std::out_of_range);
  EXPECT_THROW(rd->frame_count(-1), std::out_of_range);
}

TEST_F(RawDataset, RoundTripWithoutGroundTruth) {
  const std::string path = file("nogt.h5");
  auto recs = write_sim(path, 3, /*with_gt=*/false);
  auto rd = RawDatasetReader::open(path);
  ASSERT_EQ(rd->size(), 3);
  for (int k = 0; k < 3; ++k) {
    EXPECT_FALSE(rd->has_ground_truth(k));
    TrajectoryRecord r = rd->read(k, true);
    EXPECT_FALSE(r.ground_truth.has_value());
    EXPECT_TRUE(same_rows(r.q, recs[k].q));
    expect_jpeg_close(r.frames.back(), recs[k].frames.back(), "frame");
  }
  std::string s = dataset_summary(*rd);
  EXPECT_NE(s.find("| ground truth | 0 of 3 trajectories |"), std::string::npos) << s;
  EXPECT_EQ(s.find("Initial displacement"), std::string::npos) << s;
}

TEST_F(RawDataset, AppendValidatesRecord) {
  auto w = RawDatasetWriter::create(file("v.h5"), make_info(1));
  TrajectoryRecord r = make_record(0, true);
  r.q.pop_back();
  std::string msg = throw_message([&] { w->append(r); });
  EXPECT_NE(msg.find("q has 2 entries, frames has 3"), std::string::npos) << msg;
  EXPECT_EQ(w->completed(), 0);
  TrajectoryRecord bad_img = make_record(0, false);
  bad_img.frames[1] = cv::Mat(kH, kW, CV_8UC1, cv::Scalar(0));
  EXPECT_THROW(w->append(bad_img), std::invalid_argument);
  w->append(make_record(0, true));  // the failed appends left nothing behind
  EXPECT_EQ(w->completed(), 1);
  w->close();
  EXPECT_EQ(RawDatasetReader::open(file("v.h5"))->size(), 1);
}

TEST_F(RawDataset, CreateRefusesExistingFile) {
  const std::string path = file("exists.h5");
  write_sim(path, 2);
  const std::string before = read_all(path);
  std::string msg = throw_message([&] { RawDatasetWriter::create(path, make_info(1)); });
  EXPECT_NE(msg.find(path), std::string::npos) << msg;
  EXPECT_NE(msg.find("already exists"), std::string::npos) << msg;
  EXPECT_EQ(read_all(path), before);  // untouched
  EXPECT_EQ(RawDatasetReader::open(path)->size(), 2);
  // Not only HDF5 files: any existing path is refused.
  std::ofstream(file("note.txt")) << "keep me";
  EXPECT_THROW(RawDatasetWriter::create(file("note.txt"), make_info(1)), std::runtime_error);
  EXPECT_EQ(read_all(file("note.txt")), "keep me");
}

// Run only as the child of ResumeAfterHardKill: writes two trajectories and is then SIGKILLed, so the
// file is never closed.
TEST(RawDatasetChild, WriteTwoThenDie) {
  const char* path = std::getenv("WMVS_RAW_CHILD_PATH");
  if (!path) GTEST_SKIP() << "helper for RawDataset.ResumeAfterHardKill (runs only in its child process)";
  auto w = RawDatasetWriter::create(path, make_info(4));
  w->append(make_record(0, true));
  w->append(make_record(1, true));
  std::fflush(nullptr);
  ::kill(::getpid(), SIGKILL);
}

TEST_F(RawDataset, ResumeAfterHardKill) {
  const std::string straight = file("straight.h5"), resumed = file("resumed.h5");
  write_sim(straight, 4);

  // A child process (this binary, fresh) writes two trajectories and is killed without closing the file.
  const std::string cmd = "WMVS_RAW_CHILD_PATH='" + resumed + "' /proc/" + std::to_string(::getpid()) +
                          "/exe --gtest_filter=RawDatasetChild.WriteTwoThenDie >/dev/null 2>&1";
  std::system(cmd.c_str());
  ASSERT_TRUE(fs::exists(resumed));
  {
    // The unfinished file is valid: it holds the two finished trajectories, and the split it reports
    // is the planned one restricted to them.
    auto rd = RawDatasetReader::open(resumed);
    EXPECT_EQ(rd->size(), 2);
    EXPECT_EQ(rd->info().planned, 4);
    for (auto* v : {&rd->info().split.train, &rd->info().split.val, &rd->info().split.test})
      for (int64_t k : *v) EXPECT_LT(k, 2);
    EXPECT_NO_THROW(rd->read(1, true));
  }

  // Then simulate being killed in the middle of the third append: a group with some datasets, no marker.
  {
    std::lock_guard lock(wm::data::h5::mutex());
    H5::H5File f(resumed, H5F_ACC_RDWR);
    H5::Group g = f.createGroup("/trajectories/000002");
    wm::data::h5::write_attr(g, "frames", int64_t(5));
    std::vector<double> t{0, 0.2, 0.4, 0.6, 0.8};
    wm::data::h5::write_f64(g, "t", t.data(), {5});
    f.close();
  }
  EXPECT_EQ(RawDatasetReader::open(resumed)->size(), 2);  // a reader ignores the incomplete group
  auto w = RawDatasetWriter::resume(resumed);
  EXPECT_EQ(w->completed(), 2);
  EXPECT_EQ(w->info().source, "simulator");
  EXPECT_EQ(w->info().split.train, make_split(4, 7).train);
  w->append(make_record(2, true));
  w->append(make_record(3, true));
  w->close();
  w.reset();

  auto a = RawDatasetReader::open(straight), b = RawDatasetReader::open(resumed);
  expect_same_content(*a, *b);
  a.reset(), b.reset();  // HDF5 refuses a read-write open while the file is open read-only
  // Resuming a finished file is a no-op that keeps numbering.
  EXPECT_EQ(RawDatasetWriter::resume(resumed)->completed(), 4);
}

TEST_F(RawDataset, TruncatedAndForeignFilesNameThePath) {
  const std::string good = file("good.h5");
  write_sim(good, 3);
  const std::string bytes = read_all(good);
  const std::string trunc = file("trunc.h5"), text = file("text.h5"), missing = file("missing.h5");
  std::ofstream(trunc, std::ios::binary).write(bytes.data(), std::streamsize(bytes.size() / 2));
  std::ofstream(text) << "this is not an HDF5 file\n";
  for (const auto& p : {trunc, text, missing}) {
    std::string msg = throw_message([&] { RawDatasetReader::open(p); });
    EXPECT_NE(msg.find(p), std::string::npos) << msg;
    std::string msg2 = throw_message([&] { RawDatasetWriter::resume(p); });
    EXPECT_NE(msg2.find(p), std::string::npos) << msg2;
  }
  EXPECT_NE(throw_message([&] { RawDatasetReader::open(text); }).find("not an HDF5 file"), std::string::npos);
  EXPECT_NE(throw_message([&] { RawDatasetReader::open(trunc); }).find("truncated"), std::string::npos);
  // An HDF5 file that is not a raw dataset.
  const std::string other = file("other.h5");
  {
    std::lock_guard lock(wm::data::h5::mutex());
    H5::H5File f(other, H5F_ACC_EXCL);
    f.createGroup("/something");
  }
  std::string msg = throw_message([&] { RawDatasetReader::open(other); });
  EXPECT_NE(msg.find(other + ": not a wmvs raw dataset"), std::string::npos) << msg;
}

TEST_F(RawDataset, MalformedContentErrorsNameTheDataset) {
  const std::string path = file("bad.h5");
  write_sim(path, 3);
  {
    std::lock_guard lock(wm::data::h5::mutex());
    H5::H5File f(path, H5F_ACC_RDWR);
    H5::Group g = f.openGroup("/trajectories/000001");  // T = 4
    H5Ldelete(g.getId(), "q", H5P_DEFAULT);
    std::vector<double> q(4 * 6, 0.0);
    wm::data::h5::write_f64(g, "q", q.data(), {4, 6});
    H5::Group g2 = f.openGroup("/trajectories/000002");
    H5Ldelete(g2.getId(), "frames", H5P_DEFAULT);
    wm::data::h5::write_vlen(g2, "frames",
                             std::vector<std::vector<uint8_t>>(5, std::vector<uint8_t>{1, 2, 3}));
  }
  auto rd = RawDatasetReader::open(path);
  std::string msg = throw_message([&] { rd->read(1); });
  EXPECT_NE(msg.find(path + ": /trajectories/000001/q has shape (4,6), expected (T,7) with T=4"),
            std::string::npos)
      << msg;
  msg = throw_message([&] { rd->read(2); });
  EXPECT_NE(msg.find(path + ": /trajectories/000002/frames[0] is not a decodable JPEG"), std::string::npos)
      << msg;
  EXPECT_NO_THROW(rd->read(0, true));
  rd.reset();

  // A split index beyond the file's trajectories.
  {
    std::lock_guard lock(wm::data::h5::mutex());
    H5::H5File f(path, H5F_ACC_RDWR);
    H5::Group s = f.openGroup("/split");
    H5Ldelete(s.getId(), "test", H5P_DEFAULT);
    wm::data::h5::write_i64(s, "test", {99});
  }
  msg = throw_message([&] { RawDatasetReader::open(path); });
  EXPECT_NE(msg.find(path + ": /split/test holds index 99, but the file has 3 trajectories"),
            std::string::npos)
      << msg;
  // An index in two partitions.
  {
    std::lock_guard lock(wm::data::h5::mutex());
    H5::H5File f(path, H5F_ACC_RDWR);
    H5::Group s = f.openGroup("/split");
    H5Ldelete(s.getId(), "test", H5P_DEFAULT);
    wm::data::h5::write_i64(s, "test", {make_split(3, 7).train.at(0)});
  }
  msg = throw_message([&] { RawDatasetReader::open(path); });
  EXPECT_NE(msg.find("appears in more than one partition"), std::string::npos) << msg;
}

TEST_F(RawDataset, UnfinishedFileSplitBeyondPlannedIsAnError) {
  const std::string path = file("unfinished.h5");
  DatasetInfo info = make_info(4);
  info.split.test.push_back(7);  // beyond the 4 planned
  auto w = RawDatasetWriter::create(path, info);
  w->append(make_record(0, false));
  w->close();
  std::string msg = throw_message([&] { RawDatasetReader::open(path); });
  EXPECT_NE(msg.find(path + ": /split/test holds index 7, but the collection planned 4 trajectories"),
            std::string::npos)
      << msg;
}

TEST_F(RawDataset, SetSplitRewritesSplit) {
  const std::string path = file("short.h5");
  auto w = RawDatasetWriter::create(path, make_info(10));  // planned 10, stopped after 2
  w->append(make_record(0, false));
  w->append(make_record(1, false));
  w->close();
  {
    auto rd = RawDatasetReader::open(path);  // unfinished: the split is restricted to the 2 present
    EXPECT_EQ(rd->size(), 2);
    const Split& s = rd->info().split;
    EXPECT_EQ(s.train.size() + s.val.size() + s.test.size(), 2u);
  }
  auto r = RawDatasetWriter::resume(path);
  r->set_split(make_split(2, 7));
  r->close();
  auto rd = RawDatasetReader::open(path);
  EXPECT_EQ(rd->size(), 2);
  EXPECT_EQ(rd->info().split.train.size() + rd->info().split.val.size() + rd->info().split.test.size(), 2u);
}

TEST_F(RawDataset, SummaryReportsLengthsAndDisplacements) {
  const std::string path = file("sum.h5");
  write_sim(path, 4);
  auto rd = RawDatasetReader::open(path);
  const std::string s = dataset_summary(*rd);
  for (const char* want : {
           "| trajectories | 4 (planned 4) |",
           "| frames | 18 |",  // 3 + 4 + 5 + 6
           "| ground truth | 4 of 4 trajectories |",
           "| 3 | 1 | 0 |",                   // split of 4
           "| frames | 3 | 4.5 | 4.5 | 6 |",  // T = 3..6
           "| seconds (first to last frame) | 0.40 | 0.70 | 0.70 | 1.00 |",
           "| corner RMSE (px) | 400.0 | 475.0 | 550.0 | ≈ 400–500 |",
           "| TCP translation (mm) | 300.0 | 375.0 | 450.0 | 300–400 |",
           "| TCP rotation (deg) | 20.0 | 35.0 | 60.0 | 19–61 |",
       })
    EXPECT_NE(s.find(want), std::string::npos) << "missing: " << want << "\n" << s;
  EXPECT_NEAR(rotation_angle({0, 0, 0, 1, 0, 0, 0}, {0, 0, 0, 0, 0, 0, -1}), M_PI, 1e-12);  // 180 deg about z
  EXPECT_NEAR(rotation_angle({0, 0, 0, 1, 0, 0, 0}, {0, 0, 0, -1, 0, 0, 0}), 0.0, 1e-12);   // q == -q
}

namespace {
// A folder in the documented import layout: <root>/<traj>/{goal.png, initial.png, frames/, joints.csv}.
struct ImportFixture {
  std::vector<std::vector<cv::Mat>> frames;  // RGB
  std::vector<std::vector<std::array<double, 15>>> rows;
};
ImportFixture make_import_folder(const fs::path& root) {
  ImportFixture fx;
  const char* names[] = {"run_b", "run_a"};  // created out of order: import sorts by name
  for (int k = 0; k < 2; ++k) {
    fs::path d = root / names[k];
    fs::create_directories(d / "frames");
    auto bgr = [](const cv::Mat& rgb) {
      cv::Mat b;
      cv::cvtColor(rgb, b, cv::COLOR_RGB2BGR);
      return b;
    };
    cv::imwrite((d / "goal.png").string(), bgr(noise_rgb(900 + k)));
    cv::imwrite((d / "initial.png").string(), bgr(noise_rgb(950 + k)));
    const int T = 3 + k;
    std::ofstream csv(d / "joints.csv");
    csv << "t,q1,q2,q3,q4,q5,q6,q7,dq1,dq2,dq3,dq4,dq5,dq6,dq7\n";
    std::vector<cv::Mat> fr;
    std::vector<std::array<double, 15>> rw;
    wm::Rng rng(31 + k);
    for (int i = 0; i < T; ++i) {
      char name[32];
      std::snprintf(name, sizeof name, "%06d.png", i);
      fr.push_back(noise_rgb(3000 + 10 * k + i));
      cv::imwrite((d / "frames" / name).string(), bgr(fr.back()));
      std::array<double, 15> row;
      row[0] = 100.0 + 0.21 * i;  // absolute robot clock: the importer makes it relative
      for (int j = 1; j < 15; ++j) row[j] = rng.uniform(-2, 2);
      rw.push_back(row);
      char buf[64];
      for (int j = 0; j < 15; ++j) {
        std::snprintf(buf, sizeof buf, "%.17g", row[j]);
        csv << (j ? "," : "") << buf;
      }
      csv << "\n";
    }
    fx.frames.push_back(fr);
    fx.rows.push_back(rw);
  }
  // Sorted order: run_a (k = 1) first.
  std::swap(fx.frames[0], fx.frames[1]);
  std::swap(fx.rows[0], fx.rows[1]);
  return fx;
}
}  // namespace

TEST_F(RawDataset, ImportFolder) {
  const fs::path root = dir_ / "logs";
  ImportFixture fx = make_import_folder(root);
  const std::string out = file("imported.h5");
  EXPECT_EQ(import_folder(root.string(), out, 5), 2);
  auto rd = RawDatasetReader::open(out);
  ASSERT_EQ(rd->size(), 2);
  EXPECT_EQ(rd->info().source, "import:" + root.string());
  EXPECT_EQ(rd->info().split.train, make_split(2, 5).train);
  for (int k = 0; k < 2; ++k) {
    EXPECT_FALSE(rd->has_ground_truth(k));
    TrajectoryRecord r = rd->read(k, true);
    EXPECT_FALSE(r.ground_truth.has_value());
    const auto& rows = fx.rows[k];
    ASSERT_EQ(r.t.size(), rows.size());
    for (size_t i = 0; i < rows.size(); ++i) {
      EXPECT_EQ(r.t[i], rows[i][0] - rows[0][0]);
      EXPECT_EQ(r.dt[i], i == 0 ? 0.2 : rows[i][0] - rows[i - 1][0]);
      for (int j = 0; j < 7; ++j) {
        EXPECT_EQ(r.q[i][j], rows[i][1 + j]);
        EXPECT_EQ(r.dq[i][j], rows[i][8 + j]);
      }
      expect_jpeg_close(r.frames[i], fx.frames[k][i], "imported frame");
    }
  }
}

TEST_F(RawDataset, ImportErrorsNameFileAndLine) {
  const fs::path root = dir_ / "logs";
  make_import_folder(root);
  const std::string out = file("imported.h5");
  const fs::path csv = root / "run_a" / "joints.csv";
  std::string good = read_all(csv);

  // Line 3 loses a column.
  {
    std::stringstream in(good);
    std::string l1, l2, l3, rest, line;
    std::getline(in, l1), std::getline(in, l2), std::getline(in, l3);
    while (std::getline(in, line)) rest += line + "\n";
    l3 = l3.substr(0, l3.rfind(','));
    std::ofstream(csv) << l1 << "\n" << l2 << "\n" << l3 << "\n" << rest;
  }
  std::string msg = throw_message([&] { import_folder(root.string(), out, 5); });
  EXPECT_NE(msg.find(csv.string() + ":3: expected 15 columns"), std::string::npos) << msg;
  EXPECT_FALSE(fs::exists(out));  // the partial output is removed

  // A non-numeric cell on line 2.
  {
    std::string bad = good;
    size_t p = bad.find('\n') + 1;
    bad.replace(p, bad.find(',', p) - p, "abc");
    std::ofstream(csv) << bad;
  }
  msg = throw_message([&] { import_folder(root.string(), out, 5); });
  EXPECT_NE(msg.find(csv.string() + ":2: column 1 (t) 'abc' is not a finite number"), std::string::npos)
      << msg;

  // One row more than there are frames.
  std::ofstream(csv) << good << "200,0,0,0,0,0,0,0,0,0,0,0,0,0,0\n";
  msg = throw_message([&] { import_folder(root.string(), out, 5); });
  EXPECT_NE(
      msg.find((root / "run_a" / "frames").string() + ": 4 frames, but " + csv.string() + " has 5 rows"),
      std::string::npos)
      << msg;

  // A missing image.
  std::ofstream(csv) << good;
  fs::remove(root / "run_b" / "goal.png");
  msg = throw_message([&] { import_folder(root.string(), out, 5); });
  EXPECT_NE(msg.find((root / "run_b" / "goal.png").string() + ": missing file"), std::string::npos) << msg;
  EXPECT_FALSE(fs::exists(out));
}

TEST_F(RawDataset, H5pyCrossCheck) {
  if (std::system("/usr/bin/python3 -c 'import h5py' >/dev/null 2>&1") != 0)
    GTEST_SKIP() << "python3 h5py is not installed (scripts/test.sh installs python3-h5py); layout not "
                    "cross-checked";
  const std::string sim = file("sim.h5");
  write_sim(sim, 4);
  const std::string script = std::string(WMVS_SOURCE_DIR) + "/tests/h5py_check.py";
  EXPECT_EQ(std::system(("/usr/bin/python3 " + script + " '" + sim + "' 4 4").c_str()), 0);
  const fs::path root = dir_ / "logs";
  make_import_folder(root);
  const std::string imp = file("imported.h5");
  import_folder(root.string(), imp, 5);
  EXPECT_EQ(std::system(("/usr/bin/python3 " + script + " '" + imp + "' 2 0").c_str()), 0);
}
