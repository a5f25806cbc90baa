# TFMessage alone, with the upstream definition, so the DDS type name (tf2_msgs::msg::dds_::TFMessage_) and the
# RIHS01 type hash equal those of a ROS installation's tf2_msgs.
cmake_minimum_required(VERSION 3.20)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(rosidl_default_generators REQUIRED)

# The PyPI wheels export their Python targets with the include paths of the machine that built them
# (/opt/python/...); replace every path that does not exist here with this interpreter's and NumPy's.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module)
execute_process(COMMAND "${Python3_EXECUTABLE}" -c "import numpy; print(numpy.get_include())"
                OUTPUT_VARIABLE numpy_include OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
foreach(dependency geometry_msgs std_msgs builtin_interfaces)
  set(target "${dependency}::${dependency}__rosidl_generator_py")
  if(TARGET "${target}")
    get_target_property(includes "${target}" INTERFACE_INCLUDE_DIRECTORIES)
    set(present "")
    foreach(path IN LISTS includes)
      if(EXISTS "${path}")
        list(APPEND present "${path}")
      endif()
    endforeach()
    list(APPEND present ${Python3_INCLUDE_DIRS} "${numpy_include}")
    set_target_properties("${target}" PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${present}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME} "msg/TFMessage.msg" DEPENDENCIES geometry_msgs)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
