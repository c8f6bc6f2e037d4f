# The Python client (python/polarig, standard library only): its package
# (the in-tree build backend, pip install without an index), its WebSocket
# framing against a scripted loopback server, and the client against the
# real polarigd on the embedded simulated rig (Unix socket; TCP and
# WebSocket in test_client_net.py). The daemon tests run serially: QC waits
# for the SCHED_IDLE reconstruction, which a parallel test would starve.
find_package(Python3 COMPONENTS Interpreter REQUIRED)
set(py_env "PYTHONPATH=${PROJECT_SOURCE_DIR}/python" "POLARIGD=$<TARGET_FILE:polarigd>" "PYTHONDONTWRITEBYTECODE=1"
  "POLARIG_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
foreach(t package websocket_framing client_unix client_net)
  add_test(NAME python_${t} COMMAND ${Python3_EXECUTABLE} -m unittest -v test_${t}
    WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR})
  set_tests_properties(python_${t} PROPERTIES LABELS "python" TIMEOUT 240 ENVIRONMENT "${py_env}")
endforeach()
set_tests_properties(python_client_unix python_client_net PROPERTIES LABELS "python;sim" RUN_SERIAL TRUE)
