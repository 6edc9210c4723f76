cmake_minimum_required(VERSION 3.16)
project(quickseg_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

include(cmake/fix_wheel_include_dirs.cmake)
quickseg_fix_imported_python_include_dirs()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Instance.msg"
  "msg/InstanceArray.msg"
  "msg/AnnotatedImage.msg"
  "msg/TrainingScene.msg"
  "msg/TrainerStatus.msg"
  "msg/ItemTable.msg"
  "srv/DetectInstances.srv"
  "srv/TeachItem.srv"
  "srv/ListItems.srv"
  "srv/ForgetItem.srv"
  "srv/RenameItem.srv"
  "srv/ServeCheckpoint.srv"
  DEPENDENCIES builtin_interfaces std_msgs sensor_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
