# Install rules, the CMake package and pkg-config files, the service files and
# the Debian packages (docs/deploy.md). Kept in one place so the module
# CMakeLists stay about building.
#
# Components: `runtime` (the commands, protocols, docs, service files) and
# `dev` (static libraries, headers, CMake package, pkg-config), packaged as
# polarig and polarig-dev.
include(CMakePackageConfigHelpers)

# ---- libraries another project links -----------------------------------
# The reconstruction core (with common, whose headers its API uses) and, in a
# full build, the driver kit. polarig_warnings is exported only because a
# static library names its private links; it carries nothing outside the build.
set(polarig_exported polarig_common polarig_reconstruction polarig_warnings)
set(polarig_header_dirs ${PROJECT_SOURCE_DIR}/common/include ${PROJECT_SOURCE_DIR}/reconstruction/include)
set_target_properties(polarig_common PROPERTIES EXPORT_NAME common)
set_target_properties(polarig_reconstruction PROPERTIES EXPORT_NAME reconstruction)
set_target_properties(polarig_warnings PROPERTIES EXPORT_NAME internal_warnings)
if(TARGET polarig_drivers)
  list(APPEND polarig_exported polarig_drivers)
  list(APPEND polarig_header_dirs ${PROJECT_SOURCE_DIR}/drivers/include)
  set_target_properties(polarig_drivers PROPERTIES EXPORT_NAME drivers)
  set(POLARIG_HAVE_DRIVER_KIT TRUE)
else()
  set(POLARIG_HAVE_DRIVER_KIT FALSE)
endif()
install(TARGETS ${polarig_exported} EXPORT polarigTargets
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT dev
  INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
foreach(dir IN LISTS polarig_header_dirs)
  install(DIRECTORY ${dir}/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR} COMPONENT dev
    FILES_MATCHING PATTERN "*.h")
endforeach()

set(polarig_cmake_dir ${CMAKE_INSTALL_LIBDIR}/cmake/polarig)
install(EXPORT polarigTargets NAMESPACE polarig:: DESTINATION ${polarig_cmake_dir} COMPONENT dev)
configure_package_config_file(polarigConfig.cmake.in ${CMAKE_CURRENT_BINARY_DIR}/polarigConfig.cmake
  INSTALL_DESTINATION ${polarig_cmake_dir})
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/polarigConfigVersion.cmake
  COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/polarigConfig.cmake ${CMAKE_CURRENT_BINARY_DIR}/polarigConfigVersion.cmake
  DESTINATION ${polarig_cmake_dir} COMPONENT dev)

# pkg-config: prefix relative to the .pc file, so an unpacked tree works too.
set(pc_dir ${CMAKE_INSTALL_LIBDIR}/pkgconfig)
file(RELATIVE_PATH pc_to_prefix /${pc_dir} /)
set(POLARIG_PC_PREFIX "\${pcfiledir}/${pc_to_prefix}")
string(REGEX REPLACE "/$" "" POLARIG_PC_PREFIX "${POLARIG_PC_PREFIX}")
set(pc_files polarig-reconstruction)
if(POLARIG_HAVE_DRIVER_KIT)
  list(APPEND pc_files polarig-drivers)
endif()
foreach(pc IN LISTS pc_files)
  configure_file(${pc}.pc.in ${CMAKE_CURRENT_BINARY_DIR}/${pc}.pc @ONLY)
  install(FILES ${CMAKE_CURRENT_BINARY_DIR}/${pc}.pc DESTINATION ${pc_dir} COMPONENT dev)
endforeach()

# ---- commands, data, docs ----------------------------------------------
install(TARGETS polarig RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR} COMPONENT runtime)
install(FILES ${PROJECT_SOURCE_DIR}/README.md DESTINATION ${CMAKE_INSTALL_DOCDIR} COMPONENT runtime)
install(DIRECTORY ${PROJECT_SOURCE_DIR}/docs/ DESTINATION ${CMAKE_INSTALL_DOCDIR} COMPONENT runtime)

if(TARGET polarigd)
  install(TARGETS polarigd RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR} COMPONENT runtime)
  set(data_dir ${CMAKE_INSTALL_DATADIR}/polarig)
  file(GLOB shipped_protocols ${PROJECT_SOURCE_DIR}/config/protocols/*.json)
  install(FILES ${shipped_protocols} DESTINATION ${data_dir}/protocols COMPONENT runtime)
  install(FILES ${PROJECT_SOURCE_DIR}/config/rig.sim.json ${PROJECT_SOURCE_DIR}/docs/examples/rig.stage.json
    DESTINATION ${data_dir}/examples COMPONENT runtime)
  # The operator console polarigd serves at / (server.http); found there by
  # polarigd next to its installed binary (daemon/src/console_dir.cpp).
  if(EXISTS ${PROJECT_SOURCE_DIR}/console)
    install(DIRECTORY ${PROJECT_SOURCE_DIR}/console/ DESTINATION ${data_dir}/console COMPONENT runtime
      PATTERN "node_modules" EXCLUDE)
  endif()

  # The service's rig: the simulated rig, storing under the StateDirectory.
  file(READ ${PROJECT_SOURCE_DIR}/config/rig.sim.json service_rig)
  string(JSON service_rig SET "${service_rig}" storage root "\"/var/lib/polarig\"")
  string(JSON service_rig SET "${service_rig}" description
    "\"The simulated rig as a service: replace the devices with the stage's (examples in ${CMAKE_INSTALL_DATADIR}/polarig/examples).\"")
  file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/rig.json "${service_rig}\n")

  # systemd, sysusers, udev: under the prefix (/usr/lib/... for the package).
  install(FILES systemd/polarig.sysusers DESTINATION lib/sysusers.d RENAME polarig.conf COMPONENT runtime)
  install(FILES udev/60-polarig.rules DESTINATION lib/udev/rules.d COMPONENT runtime)
  # Paths known only at install time (cmake --install --prefix, or CPack's
  # /usr): the unit's ExecStart and config dir, and /etc itself, which is
  # /etc for the /usr prefix and PREFIX/etc otherwise (GNUInstallDirs' rule).
  install(CODE "
    if(CMAKE_INSTALL_PREFIX STREQUAL \"/usr\")
      set(polarig_etc /etc)
    else()
      set(polarig_etc \"\${CMAKE_INSTALL_PREFIX}/etc\")
    endif()
    file(READ \"${CMAKE_CURRENT_SOURCE_DIR}/systemd/polarigd.service.in\" unit)
    string(REPLACE \"@POLARIG_BIN_DIR@\" \"\${CMAKE_INSTALL_PREFIX}/${CMAKE_INSTALL_BINDIR}\" unit \"\${unit}\")
    string(REPLACE \"@POLARIG_ETC_DIR@\" \"\${polarig_etc}/polarig\" unit \"\${unit}\")
    string(REPLACE \"@POLARIG_DOC_DIR@\" \"\${CMAKE_INSTALL_PREFIX}/${CMAKE_INSTALL_DOCDIR}\" unit \"\${unit}\")
    file(WRITE \"${CMAKE_CURRENT_BINARY_DIR}/polarigd.service\" \"\${unit}\")
    file(INSTALL \"${CMAKE_CURRENT_BINARY_DIR}/polarigd.service\"
      DESTINATION \"\${CMAKE_INSTALL_PREFIX}/lib/systemd/system\")
    file(INSTALL \"${CMAKE_CURRENT_BINARY_DIR}/rig.json\" DESTINATION \"\${polarig_etc}/polarig\")
    file(INSTALL \"${CMAKE_CURRENT_SOURCE_DIR}/polarig-socket.sh\" DESTINATION \"\${polarig_etc}/profile.d\"
      RENAME polarig.sh)
  " COMPONENT runtime)
endif()

# ---- Debian packages (cpack -G DEB) ------------------------------------
set(CPACK_GENERATOR DEB)
set(CPACK_PACKAGE_NAME polarig)
set(CPACK_PACKAGE_VENDOR "polarig")
set(CPACK_PACKAGE_CONTACT "polarig maintainers <polarig@localhost>")
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY "polarized spherical-gradient light stage control daemon and tools")
set(CPACK_PACKAGE_VERSION ${PROJECT_VERSION})
# DESTDIR staging with the real prefix: the install(CODE) above sees /usr.
set(CPACK_SET_DESTDIR ON)
set(CPACK_PACKAGING_INSTALL_PREFIX /usr)
set(CPACK_INSTALL_PREFIX /usr)
set(CPACK_STRIP_FILES ON)
set(CPACK_DEB_COMPONENT_INSTALL ON)
set(CPACK_COMPONENTS_ALL runtime dev)
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
set(CPACK_DEBIAN_PACKAGE_SECTION science)
set(CPACK_DEBIAN_RUNTIME_PACKAGE_NAME polarig)
set(CPACK_DEBIAN_DEV_PACKAGE_NAME polarig-dev)
set(CPACK_DEBIAN_DEV_PACKAGE_SECTION libdevel)
# The commands' shared libraries, from dpkg-shlibdeps (dpkg-dev).
set(CPACK_DEBIAN_RUNTIME_PACKAGE_SHLIBDEPS ON)
set(CPACK_DEBIAN_RUNTIME_PACKAGE_DEPENDS "systemd (>= 247)")
# Static libraries: their users link what they link.
set(CPACK_DEBIAN_DEV_PACKAGE_DEPENDS
  "libopencv-dev (>= 4.5), libeigen3-dev, nlohmann-json3-dev (>= 3.9)")
if(POLARIG_HAVE_DRIVER_KIT)
  string(APPEND CPACK_DEBIAN_DEV_PACKAGE_DEPENDS ", libspdlog-dev")
endif()
if(TARGET polarigd)
  # The service account, systemd and udev reloads, /etc/polarig as conffiles.
  set(CPACK_DEBIAN_RUNTIME_PACKAGE_CONTROL_EXTRA
    ${CMAKE_CURRENT_SOURCE_DIR}/debian/postinst ${CMAKE_CURRENT_SOURCE_DIR}/debian/prerm
    ${CMAKE_CURRENT_SOURCE_DIR}/debian/postrm ${CMAKE_CURRENT_SOURCE_DIR}/debian/conffiles)
  set(CPACK_DEBIAN_RUNTIME_PACKAGE_CONTROL_STRICT_PERMISSION ON)
endif()
include(CPack)
