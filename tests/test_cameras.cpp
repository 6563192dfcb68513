// Camera sources: ImageFolderCamera and VideoCaptureCamera.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <stdexcept>
#include <string>

#include <unistd.h>

#include <opencv2/imgcodecs.hpp>

#include "deploy/cameras/image_folder_camera.h"
#include "deploy/cameras/video_camera.h"

using namespace wm::deploy;
namespace fs = std::filesystem;

namespace {

// A fresh folder per test, removed afterwards.
struct TempFolder {
  fs::path path;
  TempFolder() {
    const auto* info = testing::UnitTest::GetInstance()->current_test_info();
    path = fs::temp_directory_path() /
           ("wmvs_cameras_" + std::string(info->name()) + "_" + std::to_string(::getpid()));
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~TempFolder() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
  std::string file(const std::string& name) const { return (path / name).string(); }
};

// A solid image given in RGB, converted to the BGR order OpenCV writes.
cv::Mat solid_bgr(cv::Vec3b rgb, int width = 640, int height = 480) {
  return cv::Mat(height, width, CV_8UC3, cv::Scalar(rgb[2], rgb[1], rgb[0]));
}

std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

void expect_contains(const std::string& text, const std::string& part) {
  EXPECT_NE(text.find(part), std::string::npos) << "'" << part << "' not in: " << text;
}

const cv::Vec3b kRed(220, 20, 30), kGreen(10, 200, 40), kBlue(30, 40, 210);  // RGB

}  // namespace

TEST(ImageFolderCamera, ReadsImagesInOrderAsRgbWithStamps) {
  TempFolder dir;
  // Written out of order, with mixed extensions and a non-image file that must be skipped.
  ASSERT_TRUE(cv::imwrite(dir.file("frame_002.png"), solid_bgr(kBlue)));
  ASSERT_TRUE(cv::imwrite(dir.file("frame_000.png"), solid_bgr(kRed)));
  ASSERT_TRUE(cv::imwrite(dir.file("frame_001.PNG"), solid_bgr(kGreen)));
  std::ofstream(dir.file("notes.txt")) << "not an image";

  ImageFolderCamera camera(dir.path.string(), Intrinsics{});
  ASSERT_EQ(camera.files().size(), 3u);
  Frame frame;
  const cv::Vec3b expected[3] = {kRed, kGreen, kBlue};
  const uchar* buffer = nullptr;
  for (int i = 0; i < 3; ++i) {
    ASSERT_TRUE(camera.grab(frame)) << "frame " << i;
    ASSERT_EQ(frame.rgb.type(), CV_8UC3);
    ASSERT_EQ(frame.rgb.cols, 640);
    ASSERT_EQ(frame.rgb.rows, 480);
    EXPECT_EQ(frame.rgb.at<cv::Vec3b>(0, 0), expected[i]) << "frame " << i;
    EXPECT_EQ(frame.rgb.at<cv::Vec3b>(479, 639), expected[i]) << "frame " << i;
    EXPECT_DOUBLE_EQ(frame.stamp, 0.2 * i);
    if (i == 0) buffer = frame.rgb.data;
    EXPECT_EQ(frame.rgb.data, buffer) << "the output buffer is reused";
  }
  EXPECT_FALSE(camera.grab(frame));

  ImageFolderCamera fast(dir.path.string(), Intrinsics{}, 0.05);
  ASSERT_TRUE(fast.grab(frame));
  ASSERT_TRUE(fast.grab(frame));
  EXPECT_DOUBLE_EQ(frame.stamp, 0.05);
}

TEST(ImageFolderCamera, WrongSizeNamesBothSizesAndTheFile) {
  TempFolder dir;
  ASSERT_TRUE(cv::imwrite(dir.file("small.png"), solid_bgr(kRed, 320, 240)));
  ImageFolderCamera camera(dir.path.string(), Intrinsics{});
  Frame frame;
  const std::string e = error_of([&] { camera.grab(frame); });
  expect_contains(e, "320x240");
  expect_contains(e, "640x480");
  expect_contains(e, "small.png");
}

TEST(ImageFolderCamera, EmptyOrMissingFolderAndUnreadableImage) {
  TempFolder dir;
  std::string e = error_of([&] { ImageFolderCamera(dir.path.string(), Intrinsics{}); });
  expect_contains(e, dir.path.string());
  expect_contains(e, "no .png");
  e = error_of([&] { ImageFolderCamera(dir.file("missing"), Intrinsics{}); });
  expect_contains(e, dir.file("missing"));
  expect_contains(e, "does not exist");

  std::ofstream(dir.file("broken.png")) << "these bytes are no PNG";
  ImageFolderCamera camera(dir.path.string(), Intrinsics{});
  Frame frame;
  e = error_of([&] { camera.grab(frame); });
  expect_contains(e, "broken.png");
  expect_contains(e, "cannot read");
}

TEST(VideoCaptureCamera, ReadsAnMjpgFileBackAsRgb) {
  TempFolder dir;
  const std::string path = dir.file("clip.avi");
  {
    cv::VideoWriter writer(path, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 5.0, cv::Size(640, 480));
    if (!writer.isOpened()) GTEST_SKIP() << "this OpenCV build cannot write MJPG .avi files";
    for (const cv::Vec3b& c : {kRed, kGreen, kBlue}) writer.write(solid_bgr(c));
  }
  VideoCaptureCamera camera(path, Intrinsics{});
  EXPECT_TRUE(camera.is_file());
  Frame frame;
  const cv::Vec3b expected[3] = {kRed, kGreen, kBlue};
  for (int i = 0; i < 3; ++i) {
    ASSERT_TRUE(camera.grab(frame)) << "frame " << i;
    ASSERT_EQ(frame.rgb.type(), CV_8UC3);
    const cv::Vec3b px = frame.rgb.at<cv::Vec3b>(240, 320);
    for (int ch = 0; ch < 3; ++ch)
      EXPECT_NEAR(px[ch], expected[i][ch], 12) << "frame " << i << " channel " << ch << " (JPEG is lossy)";
    EXPECT_NEAR(frame.stamp, 0.2 * i, 1e-6) << "media time at 5 fps";
  }
  EXPECT_FALSE(camera.grab(frame));

  // The model's resolution is not the file's: an error, not a resize.
  Intrinsics small;
  small.width = 320;
  small.height = 240;
  VideoCaptureCamera wrong(path, small);
  const std::string e = error_of([&] { wrong.grab(frame); });
  expect_contains(e, "640x480");
  expect_contains(e, "320x240");
  expect_contains(e, "clip.avi");
}

TEST(VideoCaptureCamera, UnopenableSourceIsNamed) {
  for (const std::string source : {"/dev/video_wmvs_does_not_exist", "/tmp/wmvs_no_such_clip.avi"}) {
    const std::string e = error_of([&] { VideoCaptureCamera(source, Intrinsics{}); });
    expect_contains(e, "cannot open");
    expect_contains(e, source);
  }
}
