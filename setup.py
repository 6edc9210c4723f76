import os
from glob import glob

from setuptools import find_packages, setup

package_name = "quickseg_ros"


def package_files(root):
    """Files under quickseg_ros/<root>, relative to the package, for package_data."""
    base = os.path.join(package_name, root)
    return [os.path.relpath(os.path.join(d, f), package_name) for d, _, files in os.walk(base) for f in files]


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    package_data={package_name: package_files("data")},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{package_name}/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="quickseg_ros maintainers",
    maintainer_email="maintainers@quickseg.dev",
    description="Quick instance detection and segmentation of novel warehouse items (tutor-child learning)",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "camera_driver = quickseg_ros.nodes.camera_driver:main",
            "camera_drivers = quickseg_ros.nodes.camera_driver:main_multi",
            "platform_stepper = quickseg_ros.nodes.platform_stepper:main",
            "bag_record = quickseg_ros.nodes.bag_record:main",
            "bag_play = quickseg_ros.nodes.bag_play:main",
            "bag_recover = quickseg_ros.bag_io:recover_main",
            "bag_info = quickseg_ros.bag_io:info_main",
            "bag_export = quickseg_ros.bag_export:main",
            "quickseg_items = quickseg_ros.nodes.items:main",
            "quickseg_detect = quickseg_ros.nodes.detect:main",
            "quickseg_score = quickseg_ros.nodes.score:main",
            "quickseg_models = quickseg_ros.nodes.models:main",
            "quickseg_param = quickseg_ros.nodes.param:main",
            "quickseg_demo = quickseg_ros.demo:main",
            "train_tutor = quickseg_ros.tutor_training:main",
            "pretrain_child = quickseg_ros.child_pretraining:main",
            "tutor_annotator = quickseg_ros.nodes.tutor_annotator:main",
            "clutter_generator = quickseg_ros.nodes.clutter_generator:main",
            "child_trainer = quickseg_ros.nodes.child_trainer:main",
            "detection_server = quickseg_ros.nodes.detection_server:main",
            "quickseg_bringup = quickseg_ros.bringup:main",
        ],
    },
)
