"""The OpenAPI schema: what the JSON text fields hold, the statuses, and what FastAPI cannot say from
the endpoint signatures (which fields go together, that a form field is never null)."""

from __future__ import annotations

from typing import Any

from graspsam.apps.server.decoding import MAX_PROMPTS

# What the JSON text fields hold (OpenAPI contentSchema: documentation of the string's content).
_XY = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
_PROMPT_SCHEMA = {
    "type": "object",
    "properties": {
        "point_coords": {"type": "array", "items": _XY, "minItems": 1, "description": "(x, y) pixels"},
        "point_labels": {"type": "array", "items": {"enum": [0, 1]}, "description": "1 fg, 0 bg"},
        "box": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
                "description": "x_min, y_min, x_max, y_max pixels"},
        "text": {"type": "string", "minLength": 1},
    },
    "additionalProperties": False,
    "minProperties": 1,
}
PROMPTS_SCHEMA = {"anyOf": [_PROMPT_SCHEMA, {"type": "array", "items": _PROMPT_SCHEMA, "minItems": 1,
                                             "maxItems": MAX_PROMPTS}]}
INTRINSICS_SCHEMA = {
    "anyOf": [
        {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
        {"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 3,
                                    "maxItems": 3}, "minItems": 3, "maxItems": 3},
        {"type": "object", "required": ["fx", "fy", "cx", "cy"],
         "properties": {k: {"type": "number"} for k in ("fx", "fy", "cx", "cy")}},
    ]
}
# What the file fields take (any format PIL reads is decoded; these are the ones to send).
UPLOAD_MEDIA_TYPES = {
    "image": "image/png, image/jpeg, application/x-npy",
    "depth": "image/png, image/tiff, application/x-npy",
}
ERROR_STATUSES = {
    400: "the upload is not a readable image or array",
    404: "unknown model or image_id",
    413: "the request, an upload, or the pixels an image declares are over the limit",
    422: "invalid fields, prompts or intrinsics (the detail names the problem); or text prompts on a "
    "server whose text model is refused (pickle weights)",
    503: "the text model or the rerank model could not be loaded on this server",
}


def build_openapi(app: Any) -> dict[str, Any]:
    """``app``'s OpenAPI schema, built once: FastAPI's, with the constraints added."""
    if app.openapi_schema is None:
        from fastapi.openapi.utils import get_openapi

        schema = get_openapi(title=app.title, version=app.version, description=app.description,
                             routes=app.routes)
        body = schema["components"]["schemas"]["Body_predict_api_predict_post"]
        body["allOf"] = [
            {"anyOf": [{"required": ["image"]}, {"required": ["image_id"]}]},
            {"anyOf": [{"required": ["prompts"]},
                       {"required": ["all_objects"], "properties": {"all_objects": {"const": True}}}]},
            {"anyOf": [{"properties": {"rerank": {"const": False}}}, {"required": ["depth"]}]},
        ]
        body["dependentRequired"] = {"depth": ["intrinsics"], "intrinsics": ["depth"]}
        models = sorted(app.state.graspsam.slots)
        for name, component in schema["components"]["schemas"].items():
            if name.startswith("Body_"):  # a form field is sent or not; it is never null
                for prop in component["properties"].values():
                    options = [o for o in prop.pop("anyOf", []) if o.get("type") != "null"]
                    if len(options) == 1:
                        prop.update(options[0])
                    elif options:
                        prop["anyOf"] = options
            if "model" in component["properties"]:
                component["properties"]["model"]["enum"] = models
        predict_fields = body["properties"]
        predict_fields["prompts"].update(contentMediaType="application/json", contentSchema=PROMPTS_SCHEMA)
        predict_fields["intrinsics"].update(contentMediaType="application/json",
                                            contentSchema=INTRINSICS_SCHEMA)
        for path, files in (("/api/images", ("image",)), ("/api/predict", ("image", "depth"))):
            form = schema["paths"][path]["post"]["requestBody"]["content"]["multipart/form-data"]
            form["encoding"] = {f: {"contentType": UPLOAD_MEDIA_TYPES[f]} for f in files}
        app.openapi_schema = schema
    return app.openapi_schema
