"""The whole quickseg graph for a full ROS 2 Jazzy install (ros2 launch quickseg_ros quickseg.launch.py).

Starts the same processes as `quickseg_bringup --mode processes`: five camera drivers, the
tutor annotator, the clutter generator, the child trainer and the detection server, each with
its parameter file from the package's config/ folder.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    config = os.path.join(get_package_share_directory("quickseg_ros"), "config")
    home = LaunchConfiguration("quickseg_home")

    def node(executable, params_file, name=None):
        return Node(package="quickseg_ros", executable=executable, name=name, output="screen", emulate_tty=True,
                    parameters=[os.path.join(config, params_file)])

    return LaunchDescription([
        DeclareLaunchArgument("quickseg_home", default_value=os.path.expanduser("~/.quickseg"),
                              description="Folder of the item store and the child's checkpoints"),
        SetEnvironmentVariable("QUICKSEG_HOME", home),
        # camera_drivers hosts cam0_driver .. cam4_driver, so it keeps its own node names
        node("camera_drivers", "cameras.yaml"),
        node("tutor_annotator", "tutor_annotator.yaml", "tutor_annotator"),
        node("clutter_generator", "clutter_generator.yaml", "clutter_generator"),
        node("child_trainer", "child_trainer.yaml", "child_trainer"),
        node("detection_server", "detection_server.yaml", "detection_server"),
    ])
