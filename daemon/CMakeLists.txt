# polarigd: joins every module. The service library is linked by the tests too.
add_library(polarig_daemon STATIC src/capture_flow.cpp src/capture_service.cpp src/command_queue.cpp
  src/config_check.cpp src/console_dir.cpp src/hardware.cpp src/methods.cpp src/reconstruction_methods.cpp src/reconstruction_worker.cpp
  src/rig_lock.cpp src/service_notify.cpp src/slurm_runner.cpp src/take_results.cpp src/worker.cpp)
target_include_directories(polarig_daemon PUBLIC src)
target_compile_definitions(polarig_daemon PUBLIC POLARIG_VERSION="${PROJECT_VERSION}")
# The console's static files (console_dir.cpp): installed under share/, or this source tree's.
include(GNUInstallDirs)
target_compile_definitions(polarig_daemon PRIVATE POLARIG_CONSOLE_SOURCE_DIR="${PROJECT_SOURCE_DIR}/console"
  POLARIG_CONSOLE_INSTALL_SUBDIR="${CMAKE_INSTALL_DATADIR}/polarig/console")
target_link_libraries(polarig_daemon PUBLIC polarig_config polarig_sequencer polarig_storage
  polarig_protocol polarig_sim polarig_sim_stage polarig_drivers polarig_reconstruction polarig_geometry spdlog::spdlog PRIVATE polarig_warnings)

# Every hardware back end this build has (drivers/<name>/, each present only
# when its library was found).
foreach(backend aravis v4l2 modbus gpio ftdi)
  if(TARGET polarig_backend_${backend})
    string(TOUPPER ${backend} upper)
    target_link_libraries(polarig_daemon PUBLIC polarig_backend_${backend})
    target_compile_definitions(polarig_daemon PRIVATE POLARIG_HAVE_${upper}=1)
  endif()
endforeach()
if(TARGET polarig_backend_aravis)
  target_link_libraries(polarig_daemon PRIVATE PkgConfig::ARAVIS)  # discovery in hardware.cpp
endif()

# sd_notify and the journal (Type=notify service, docs/deploy.md); without
# libsystemd polarigd runs as before and says so when systemd expects READY=1.
pkg_check_modules(LIBSYSTEMD IMPORTED_TARGET libsystemd)
if(LIBSYSTEMD_FOUND)
  target_link_libraries(polarig_daemon PRIVATE PkgConfig::LIBSYSTEMD)
  target_compile_definitions(polarig_daemon PRIVATE POLARIG_HAVE_LIBSYSTEMD=1)
else()
  message(STATUS "polarig: libsystemd not found: no sd_notify (scripts/install-deps.sh installs libsystemd-dev)")
endif()

add_executable(polarigd src/main.cpp)
target_link_libraries(polarigd PRIVATE polarig_daemon CLI11::CLI11 polarig_warnings)
set_target_properties(polarigd PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
