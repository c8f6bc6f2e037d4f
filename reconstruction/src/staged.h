// Internal: reconstructCameraInto that says when each map is final, so
// reconstructTake writes the albedos, the mask and the exponent map while the
// normals are still being filtered (docs/reconstruction.md "Outputs").
#pragma once

#include <functional>
#include <vector>

#include "polarig/reconstruction/reconstruct.h"

namespace polarig::reconstruction::detail {

// In the order they are reported; each is reported once per call, whether or
// not the protocol makes that map (an empty Mat then). After a report the
// named maps (and the mask) are no longer written by the call.
enum class MapsReady {
  Albedos,           // albedo_diffuse, albedo_specular, mask
  SpecularExponent,  // specular_exponent
  DiffuseNormals,    // normal_diffuse
  SpecularNormals,   // normal_specular
};

// reconstructCameraInto, calling `ready` (from the calling thread) as maps
// become final; an empty function is never called.
Status reconstructCameraStaged(const CameraInfo& camera, const std::vector<ShotFrame>& shots,
                               const std::vector<Vec3>& leds, const ReconOptions& options, CameraMaps& maps,
                               const std::function<void(MapsReady)>& ready);

}  // namespace polarig::reconstruction::detail
