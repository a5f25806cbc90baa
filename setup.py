"""One distribution, two packages: the ROS-free model (riav_core) and the rclpy layer (riav_ros).

It installs with plain pip (no ROS installation needed: the rclpy wheels come from PyPI) and it is also an
ordinary ament_python package, so ``colcon build`` on a ROS 2 Jazzy machine accepts it unchanged.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "riav_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Live multi-view metric depth (RIAV-MVS) as a ROS 2 node",
    packages=find_packages(include=["riav_core", "riav_core.*", "riav_ros", "riav_ros.*"]),
    package_data={"riav_core": ["weights/*.pt"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.rviz")
         + glob("config/*.json")),
        ("share/" + PACKAGE + "/config/train", glob("config/train/*.yaml")),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
    ],
    python_requires=">=3.10",
    # torch is pinned in the setup command (`pip install torch==2.13.0` first) so pip never resolves a CUDA
    # build on its own; this range is satisfied by that CPU wheel and by any CUDA build a GPU user brings.
    install_requires=[
        "torch>=2.2",
        "numpy",
        "opencv-python-headless",
        "mcap>=1.5",  # Writer.flush (close the open chunk) is new in 1.5
        "zstandard", "lz4",     # chunks cut short are decompressed by riav_ros.bag.mcap_records directly
        "pyyaml",
        "rosbags>=0.10",        # sqlite3 bags, and message types only a bag defines (riav_ros.bag)
    ],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        # ONNX export (torch.onnx's TorchScript-based exporter needs only onnx) and the onnxruntime backend;
        # a GPU user swaps onnxruntime for onnxruntime-gpu, which provides the same module.
        "onnx": ["onnx>=1.17", "onnxruntime>=1.20"],
        "test": [
            "pytest",
            "pytest-timeout",
            "mcap-ros2-support",
            "colcon-core",          # test_colcon.py: `colcon build` accepts the ament_python package
            "colcon-ros",
            "colcon-package-selection",
            "ros-jazzy-rclpy[fastrtps]",
            "ros-jazzy-common-interfaces",
            "onnx>=1.17",
            "onnxruntime>=1.20",
        ],
    },
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "riav-depth-node = riav_ros.node.cli:main",
            "riav-replay = riav_ros.tools.replay:main",
            "riav-bag-play = riav_ros.tools.bag_play:main",
            "riav-bag-repair = riav_ros.bag.repair:main",
            "riav-make-demo-bag = riav_ros.tools.demo:make_demo_bag_main",
            "riav-make-bag = riav_ros.tools.make_bag:main",
            "riav-fit-registration = riav_core.data.registration_fit:main",
            "riav-demo = riav_ros.tools.demo:main",
            "riav-train = riav_core.train.cli:main",
            "riav-eval = riav_ros.tools.eval_cli:main",
            "riav-average-checkpoints = riav_core.train.averaging:main",
            "riav-export-onnx = riav_core.export.cli:main",
            "riav-finetune = riav_ros.tools.finetune:main",
        ],
    },
)
