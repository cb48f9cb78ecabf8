cmake_minimum_required(VERSION 3.21)
project(adaptive_reach)

find_package(ament_cmake REQUIRED)
find_package(ament_cmake_python REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(action_msgs REQUIRED)
find_package(service_msgs REQUIRED)

# The ROS 2 wheels from PyPI export include paths of the machine that built them.  CMake stops on
# "Imported target ... includes non-existent path", so drop entries that do not exist here (generator
# expressions are kept).  Harmless on apt installs, where every path exists.
get_property(_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(_target IN LISTS _imported)
  get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
  if(_dirs)
    set(_kept "")
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^\\$<" OR EXISTS "${_dir}")
        list(APPEND _kept "${_dir}")
      endif()
    endforeach()
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ArmState.msg"
  "msg/MuscleCommand.msg"
  "msg/EpisodeResult.msg"
  "msg/PolicyParameters.msg"
  "srv/ResetArm.srv"
  "srv/SavePolicy.srv"
  "srv/ChangeArm.srv"
  "action/Reach.action"
  "action/Adapt.action"
  DEPENDENCIES std_msgs geometry_msgs action_msgs service_msgs
)

# A venv inside the source tree (the PyPI route keeps it in .venv) puts numpy's include directory under
# the source directory, which CMake refuses in an installable target's interface; those paths are only
# needed while building, so mark them as build-interface paths.
get_property(_built DIRECTORY PROPERTY BUILDSYSTEM_TARGETS)
foreach(_target IN LISTS _built)
  get_target_property(_type ${_target} TYPE)
  if(NOT _type STREQUAL "UTILITY")
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(_dirs)
      set(_kept "")
      foreach(_dir IN LISTS _dirs)
        string(FIND "${_dir}" "${CMAKE_SOURCE_DIR}/" _pos)
        if(_pos EQUAL 0 AND NOT _dir MATCHES "^\\$<")
          list(APPEND _kept "$<BUILD_INTERFACE:${_dir}>")
        else()
          list(APPEND _kept "${_dir}")
        endif()
      endforeach()
      set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endif()
endforeach()

# The Python packages (the cores named after the nodes, the ROS layer, the command line; the name
# adaptive_reach is the generated interfaces'; setup.py lists the same packages).
ament_python_install_package(arm_sim)
ament_python_install_package(nops_planner)
ament_python_install_package(xcsf_policy)
ament_python_install_package(ceps_tuner)
ament_python_install_package(reach_ros)
ament_python_install_package(reach_cli)

# Executables for `ros2 run adaptive_reach <node>`.
install(PROGRAMS
  scripts/arm_sim
  scripts/nops_planner
  scripts/xcsf_policy
  scripts/ceps_tuner
  scripts/compose
  DESTINATION lib/${PROJECT_NAME})

install(DIRECTORY launch config DESTINATION share/${PROJECT_NAME})
# The shipped policies (the policy node's default, xcsf_policy.DEFAULT_POLICY, is looked for here when
# it is not found from the working directory); tuned versions saved at runtime stay out.
install(DIRECTORY policies DESTINATION share/${PROJECT_NAME} PATTERN "versions" EXCLUDE)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
