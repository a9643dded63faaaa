openapi: 3.1.0
info:
  title: posebank
  description: 3D orientation (and, with camera intrinsics, position) of a known object in an image crop,
    by matching neural features against templates rendered from its CAD mesh.
  version: 1.0.0
paths:
  /healthz:
    get:
      tags:
      - health
      summary: The process is alive
      operationId: healthz
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /readyz:
    get:
      tags:
      - health
      summary: Model and every ready object's bank are loaded
      operationId: readyz
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Readiness'
        '503':
          description: still loading (or loading failed)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Readiness'
  /pose:
    post:
      tags:
      - pose
      summary: Orientation (and, with K and bbox, position) of the object in an image crop
      operationId: estimate_pose
      requestBody:
        content:
          multipart/form-data:
            schema:
              properties:
                image:
                  type: string
                  format: binary
                  description: 'PNG or JPEG: the crop, or the full image together with bbox'
                bbox:
                  type: string
                  maxLength: 65536
                  pattern: ^(?:[ \t\r\n,]*[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?(?:[
                    \t\r\n,]+[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?){3}[ \t\r\n,]*|[
                    \t\r\n]*\[[-+0-9.eE,\[\] \t\r\n]*\][ \t\r\n]*|)$
                  description: x,y,w,h in pixels of image, separated by commas and/or spaces (or a JSON
                    list); w and h at least 1, the box overlapping the image and at most 4× its size (else
                    422 invalid_bbox)
                  example: 120,80,64,72
                mask:
                  type: string
                  format: binary
                  description: PNG of the image's size; >0 (or alpha) = object
                K:
                  type: string
                  maxLength: 65536
                  pattern: ^(?:[ \t\r\n,]*[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?(?:[
                    \t\r\n,]+[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?){8}[ \t\r\n,]*|[
                    \t\r\n]*\[[-+0-9.eE,\[\] \t\r\n]*\][ \t\r\n]*|)$
                  description: 'camera intrinsics: 9 numbers row-major, separated by commas and/or spaces
                    (or a JSON list); a pinhole matrix: fx, fy > 0, K[1][0] = 0, last row 0,0,1 (else
                    422 invalid_intrinsics)'
                  example: 572.4,0,325.3,0,573.6,242.0,0,0,1
                object_ids:
                  items:
                    type: string
                    maxLength: 16384
                  type: array
                  maxItems: 58
                  description: 'restrict to these objects; comma list or repeated field (empty: all objects)'
                top_k:
                  type: integer
                  maximum: 100.0
                  minimum: 1.0
                  default: 1
                min_confidence:
                  type: number
                  maximum: 1.0
                  minimum: 0.0
                  description: 'answer only when the best candidate''s confidence reaches this (0-1);
                    below it the answer fields are null and the candidates are still listed. Default:
                    the server''s min_confidence setting. A model without a confidence calibration refuses
                    a value above 0 (422 invalid_input)'
                box_search:
                  type: string
                  enum:
                  - 'true'
                  - 'false'
                  description: 'true (default): when the first answer is unsure, also crop from the box
                    scaled by the server''s search_scales and moved by its search_shifts, and keep the
                    most confident answer (more accurate with a detector''s boxes, up to seven times the
                    time); false: the box as given only (exact boxes, tight latency). Also accepted: 1/0,
                    yes/no, on/off'
                  default: 'true'
                refine:
                  type: string
                  enum:
                  - 'true'
                  - 'false'
                  - ''
                  description: 'true: refine the answer''s pose by render-and-compare against the object''s
                    mesh (needs K; the answer''s refinement says what happened); false: the coarse pose;
                    absent: the server''s setting render_refine (off by default). Also accepted: 1/0,
                    yes/no, on/off'
              additionalProperties: false
              type: object
              required:
              - image
            encoding:
              image:
                contentType: image/png, image/jpeg
              mask:
                contentType: image/png
          application/json:
            schema:
              properties:
                image_base64:
                  type: string
                  pattern: ^(?:data:[^,]{0,94},)?(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$
                  title: Image Base64
                  description: 'PNG or JPEG bytes, base64 (standard alphabet, padded; a data: URL prefix
                    is allowed)'
                bbox:
                  anyOf:
                  - prefixItems:
                    - type: number
                    - type: number
                    - type: number
                      minimum: 1.0
                    - type: number
                      minimum: 1.0
                    items: false
                    type: array
                    minItems: 4
                  - type: string
                    pattern: ^(?:[ \t\r\n,]*[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?(?:[
                      \t\r\n,]+[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?){3}[ \t\r\n,]*|[
                      \t\r\n]*\[[-+0-9.eE,\[\] \t\r\n]*\][ \t\r\n]*)$
                  - type: 'null'
                  title: Bbox
                  description: '[x, y, w, h] in pixels of the image (or the text form of the multipart
                    field); the box must overlap the image and be at most 4× its size (else 422 invalid_bbox)'
                K:
                  anyOf:
                  - items:
                      items:
                        type: number
                      type: array
                      maxItems: 3
                      minItems: 3
                    type: array
                    maxItems: 3
                    minItems: 3
                  - items:
                      type: number
                    type: array
                    maxItems: 9
                    minItems: 9
                  - type: string
                    pattern: ^(?:[ \t\r\n,]*[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?(?:[
                      \t\r\n,]+[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?){8}[ \t\r\n,]*|[
                      \t\r\n]*\[[-+0-9.eE,\[\] \t\r\n]*\][ \t\r\n]*)$
                  - type: 'null'
                  title: K
                  description: '3×3 intrinsics or 9 numbers row-major (or the text form of the multipart
                    field); a pinhole matrix: fx, fy > 0, K[1][0] = 0, last row 0, 0, 1 (else 422 invalid_intrinsics)'
                mask_base64:
                  anyOf:
                  - type: string
                    pattern: ^(?:data:[^,]{0,94},)?(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$
                  - type: 'null'
                  title: Mask Base64
                  description: PNG mask of the image's size, base64
                object_ids:
                  anyOf:
                  - items:
                      type: string
                    type: array
                  - type: string
                  - type: 'null'
                  title: Object Ids
                  description: 'restrict to these objects (empty: all objects)'
                top_k:
                  type: integer
                  maximum: 100.0
                  minimum: 1.0
                  title: Top K
                  default: 1
                min_confidence:
                  anyOf:
                  - type: number
                    maximum: 1.0
                    minimum: 0.0
                  - type: 'null'
                  title: Min Confidence
                  description: 'answer only when the best candidate''s confidence reaches this (0-1);
                    below it the answer fields are null and the candidates are still listed. Default:
                    the server''s min_confidence setting. A model without a confidence calibration refuses
                    a value above 0 (422 invalid_input)'
                box_search:
                  type: boolean
                  title: Box Search
                  description: 'true (default): when the first answer is unsure, also crop from the box
                    scaled by the server''s search_scales and moved by its search_shifts, and keep the
                    most confident answer (more accurate with a detector''s boxes, up to seven times the
                    time); false: the box as given only (exact boxes, tight latency)'
                  default: true
                refine:
                  anyOf:
                  - type: boolean
                  - type: 'null'
                  title: Refine
                  description: 'true: refine the answer''s pose by render-and-compare against the object''s
                    mesh (needs K; the answer''s refinement says what happened); false: the coarse pose;
                    absent: the server''s setting render_refine (off by default)'
              additionalProperties: false
              type: object
              required:
              - image_base64
              title: PoseJsonRequest
              description: The JSON alternative to the multipart form of POST /pose.
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/PoseResponse'
        '401':
          description: an API key is configured and X-API-Key is missing
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '403':
          description: an API key is configured and X-API-Key is wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '404':
          description: Not Found
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '409':
          description: Conflict
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '413':
          description: Request Entity Too Large
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '415':
          description: Unsupported Media Type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '422':
          description: 'invalid fields, or what the schema cannot say: an image that does not decode (or
            a mask of another size), a box that misses the image or dwarfs it, K not a pinhole matrix'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: Service Unavailable
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '400':
          description: 'a body that cannot be parsed (bad_request): multipart without a boundary or with
            broken framing, or over the form parser''s limits'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
      security:
      - ApiKey: []
      - {}
  /detect:
    post:
      tags:
      - pose
      summary: 'Every registered object found in a whole frame: boxes, poses and calibrated confidences'
      operationId: detect_objects
      requestBody:
        content:
          multipart/form-data:
            schema:
              properties:
                image:
                  type: string
                  format: binary
                  description: 'PNG or JPEG: the whole frame'
                K:
                  type: string
                  maxLength: 65536
                  pattern: ^(?:[ \t\r\n,]*[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?(?:[
                    \t\r\n,]+[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?){8}[ \t\r\n,]*|[
                    \t\r\n]*\[[-+0-9.eE,\[\] \t\r\n]*\][ \t\r\n]*|)$
                  description: 'camera intrinsics: 9 numbers row-major (or a JSON list); gives each detection''s
                    translation_mm'
                  example: 572.4,0,325.3,0,573.6,242.0,0,0,1
                object_ids:
                  items:
                    type: string
                    maxLength: 16384
                  type: array
                  maxItems: 60
                  description: 'look for these objects only; comma list or repeated field (empty: all)'
                max_detections:
                  type: integer
                  maximum: 100.0
                  minimum: 1.0
                  default: 10
                min_confidence:
                  type: number
                  maximum: 1.0
                  minimum: 0.0
                  description: 'list only detections whose confidence reaches this (0-1). Default: the
                    server''s detect_min_confidence setting. A model without a detection calibration refuses
                    a value above 0 (422 invalid_input)'
              additionalProperties: false
              type: object
              required:
              - image
            encoding:
              image:
                contentType: image/png, image/jpeg
          application/json:
            schema:
              properties:
                image_base64:
                  type: string
                  pattern: ^(?:data:[^,]{0,94},)?(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$
                  title: Image Base64
                  description: 'PNG or JPEG bytes, base64 (standard alphabet, padded; a data: URL prefix
                    is allowed)'
                K:
                  anyOf:
                  - items:
                      items:
                        type: number
                      type: array
                      maxItems: 3
                      minItems: 3
                    type: array
                    maxItems: 3
                    minItems: 3
                  - items:
                      type: number
                    type: array
                    maxItems: 9
                    minItems: 9
                  - type: string
                    pattern: ^(?:[ \t\r\n,]*[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?(?:[
                      \t\r\n,]+[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?){8}[ \t\r\n,]*|[
                      \t\r\n]*\[[-+0-9.eE,\[\] \t\r\n]*\][ \t\r\n]*)$
                  - type: 'null'
                  title: K
                  description: '3×3 intrinsics or 9 numbers row-major (or the text form of the multipart
                    field); a pinhole matrix: fx, fy > 0, K[1][0] = 0, last row 0, 0, 1 (else 422 invalid_intrinsics)'
                object_ids:
                  anyOf:
                  - items:
                      type: string
                    type: array
                  - type: string
                  - type: 'null'
                  title: Object Ids
                  description: 'look for these objects only (empty: all objects)'
                max_detections:
                  type: integer
                  maximum: 100.0
                  minimum: 1.0
                  title: Max Detections
                  default: 10
                min_confidence:
                  anyOf:
                  - type: number
                    maximum: 1.0
                    minimum: 0.0
                  - type: 'null'
                  title: Min Confidence
                  description: 'list only detections whose confidence reaches this (0-1). Default: the
                    server''s detect_min_confidence setting. A model without a detection calibration refuses
                    a value above 0 (422 invalid_input)'
              additionalProperties: false
              type: object
              required:
              - image_base64
              title: DetectJsonRequest
              description: The JSON alternative to the multipart form of POST /detect.
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/DetectResponse'
        '401':
          description: an API key is configured and X-API-Key is missing
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '403':
          description: an API key is configured and X-API-Key is wrong
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '404':
          description: Not Found
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '409':
          description: Conflict
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '413':
          description: Request Entity Too Large
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '415':
          description: Unsupported Media Type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '422':
          description: 'invalid fields, or what the schema cannot say: an image that does not decode,
            K not a pinhole matrix, min_confidence above 0 for a model without a detection calibration'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: Service Unavailable
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '400':
          description: 'a body that cannot be parsed (bad_request): multipart without a boundary or with
            broken framing, or over the form parser''s limits'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
      security:
      - ApiKey: []
      - {}
  /objects:
    get:
      tags:
      - objects
      summary: All objects and their build status
      operationId: list_objects
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectList'
          links:
            get_object:
              operationId: get_object
              parameters:
                object_id: $response.body#/objects/0/id
              description: its build status
            get_template_image:
              operationId: get_template_image
              parameters:
                object_id: $response.body#/objects/0/id
                index: 0
              description: its first template image
        '401':
          description: Unauthorized
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '403':
          description: Forbidden
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '422':
          description: invalid parameters (validation_error)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: 'replicas: the database or the S3 bank store cannot be reached (store_unavailable,
            bank_store_unavailable)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
      security:
      - AdminToken: []
    post:
      tags:
      - objects
      summary: Upload a mesh; its templates are rendered and embedded in the background
      operationId: register_object
      requestBody:
        content:
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/Body_register_object'
            encoding:
              mesh:
                contentType: application/octet-stream
                headers:
                  Content-Disposition:
                    description: the part's filename ends in the mesh format's extension (.ply, .obj,
                      .stl, .glb, .gltf, .zip, any case), else 422 unsupported_mesh_format
                    required: true
                    schema:
                      type: string
                      pattern: (?:^|;)[ \t]*filename="[^"]*[^"/]\.(?:[pP][lL][yY]|[oO][bB][jJ]|[sS][tT][lL]|[gG][lL][bB]|[gG][lL][tT][fF]|[zZ][iI][pP])"[
                        \t]*(?:;|$)
                    example: form-data; name="mesh"; filename="mesh.ply"
        required: true
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectCreated'
          links:
            get_object:
              operationId: get_object
              parameters:
                object_id: $response.body#/id
              description: its build status
            delete_object:
              operationId: delete_object
              parameters:
                object_id: $response.body#/id
              description: stop serving it and delete it
            get_template_image:
              operationId: get_template_image
              parameters:
                object_id: $response.body#/id
                index: 0
              description: its first template image
        '401':
          description: Unauthorized
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '403':
          description: Forbidden
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '422':
          description: invalid fields, a file that is not a mesh of its extension's format (invalid_mesh
            and its subcodes), or more templates than max_templates_per_object
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: 'the build queue is full (job_queue_full); replicas: the database or the S3 bank
            store cannot be reached (store_unavailable, bank_store_unavailable)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '400':
          description: 'a body that cannot be parsed (bad_request): multipart without a boundary or with
            broken framing, or over the form parser''s limits'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '413':
          description: Request Entity Too Large
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '415':
          description: Unsupported Media Type
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
      security:
      - AdminToken: []
  /objects/{object_id}:
    get:
      tags:
      - objects
      summary: One object's build status
      operationId: get_object
      security:
      - AdminToken: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          title: Object Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ObjectInfo'
        '401':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Unauthorized
        '403':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Forbidden
        '422':
          description: invalid parameters (validation_error)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: 'replicas: the database or the S3 bank store cannot be reached (store_unavailable,
            bank_store_unavailable)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '404':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Not Found
    delete:
      tags:
      - objects
      summary: Stop serving and delete
      operationId: delete_object
      security:
      - AdminToken: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          title: Object Id
      responses:
        '204':
          description: Successful Response
        '401':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Unauthorized
        '403':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Forbidden
        '422':
          description: invalid parameters (validation_error)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: 'replicas: the database or the S3 bank store cannot be reached (store_unavailable,
            bank_store_unavailable)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '404':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Not Found
  /objects/{object_id}/templates/{index}.png:
    get:
      tags:
      - objects
      summary: A rendered template image (the crop the bank embedded)
      operationId: get_template_image
      security:
      - AdminToken: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          title: Object Id
      - name: index
        in: path
        required: true
        schema:
          type: integer
          title: Index
      responses:
        '200':
          description: Successful Response
          content:
            image/png: {}
        '401':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Unauthorized
        '403':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Forbidden
        '422':
          description: invalid parameters (validation_error)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: 'replicas: the database or the S3 bank store cannot be reached (store_unavailable,
            bank_store_unavailable)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '404':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Not Found
        '409':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Conflict
  /objects/{object_id}/coarse-mesh:
    get:
      tags:
      - objects
      summary: The mesh reduced to at most 3,000 faces, to draw its outline
      operationId: get_coarse_mesh
      security:
      - AdminToken: []
      parameters:
      - name: object_id
        in: path
        required: true
        schema:
          type: string
          title: Object Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/CoarseMesh'
        '401':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Unauthorized
        '403':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Forbidden
        '422':
          description: invalid parameters (validation_error)
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '503':
          description: 'replicas: the database or the S3 bank store cannot be reached (store_unavailable,
            bank_store_unavailable)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
        '404':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorResponse'
          description: Not Found
  /metrics:
    get:
      tags:
      - metrics
      summary: Prometheus metrics
      operationId: metrics
      responses:
        '200':
          description: Successful Response
          content:
            text/plain; version=1.0.0; charset=utf-8:
              schema:
                type: string
components:
  schemas:
    Body_register_object:
      properties:
        mesh:
          type: string
          format: binary
          contentMediaType: application/octet-stream
          title: Mesh
          description: PLY, OBJ, STL, GLB or GLTF, or a ZIP of one of them with the files it references
            (MTL, textures, .bin); the extension picks the parser
        name:
          type: string
          maxLength: 200
          minLength: 1
          pattern: '[^ \t\n\r\f\v]'
          title: Name
          description: not only white space
        units:
          type: string
          enum:
          - mm
          - cm
          - m
          - ''
          title: Units
          description: file units; inferred if omitted or empty
        views:
          anyOf:
          - type: string
            pattern: ^[ \t]*(?:upper|full)-0*[0-4][ \t]*$
          - type: string
            maxLength: 0
          title: Views
          description: viewpoint set, e.g. upper-2 or full-2; views × in-plane copies may not exceed max_templates_per_object
            (20,000 by default; else 422)
        inplane_step_deg:
          anyOf:
          - type: number
            maximum: 360.0
            exclusiveMinimum: 0.0
          - type: string
            maxLength: 0
          title: Inplane Step Deg
          description: in-plane step in degrees; 360 = no in-plane copies
      type: object
      required:
      - mesh
      - name
      title: Body_register_object
    CoarseMesh:
      properties:
        vertices_mm:
          items:
            items:
              type: number
            type: array
          type: array
          title: Vertices Mm
          description: '(x, y, z) in millimetres, in the frame the rotations and translations refer to:
            the mesh''s own axes, centred at its bounding-box centre'
        faces:
          items:
            items:
              type: integer
            type: array
          type: array
          title: Faces
          description: triangles as indices into vertices_mm, the mesh's winding
        bounds_mm:
          items:
            items:
              type: number
            type: array
          type: array
          title: Bounds Mm
          description: 'the full mesh''s axis-aligned bounds: [min xyz, max xyz]'
        source_faces:
          type: integer
          title: Source Faces
          description: faces of the full mesh
        cell_mm:
          type: number
          title: Cell Mm
          description: 'the vertex-clustering grid''s cell: the outline is right to about this; 0 when
            the mesh was small enough to send whole'
      type: object
      required:
      - vertices_mm
      - faces
      - bounds_mm
      - source_faces
      - cell_mm
      title: CoarseMesh
      description: A coarse copy of an object's mesh, for drawing its outline over an image (the /ui page
        does).
    DetectResponse:
      properties:
        detections:
          items:
            $ref: '#/components/schemas/Detection'
          type: array
          title: Detections
        min_confidence:
          type: number
          title: Min Confidence
          description: 'the threshold applied: the request''s, else the server''s detect_min_confidence
            (0 when the model has no detection calibration)'
        proposals:
          type: integer
          title: Proposals
          description: windows the pose engine verified
        objects_searched:
          type: integer
          title: Objects Searched
          description: 'objects searched: those asked for whose cell head is ready (after a registration
            the heads are fitted in the background; a detection fits at most 8 itself)'
        objects_verified:
          type: integer
          title: Objects Verified
          description: 'objects whose proposals were verified: at most the server''s detect_objects_verified,
            those whose best window scores highest'
        model:
          $ref: '#/components/schemas/ModelInfo'
        timing_ms:
          additionalProperties:
            type: number
          type: object
          title: Timing Ms
      type: object
      required:
      - detections
      - min_confidence
      - proposals
      - objects_searched
      - objects_verified
      - model
      - timing_ms
      title: DetectResponse
      description: Every detection that reached min_confidence, best first (at most max_detections).
    Detection:
      properties:
        object_id:
          type: string
          title: Object Id
        object_name:
          type: string
          title: Object Name
        bbox:
          items:
            type: number
          type: array
          title: Bbox
          description: '[x, y, w, h] of the object in the image, pixels: the answering template''s silhouette
            box placed where the pose engine found the object'
        score:
          type: number
          title: Score
          description: the pose engine's template score at the box
        proposal:
          type: number
          title: Proposal
          description: the cell heads' mean probability over the window the detection started from (0-1)
        confidence:
          anyOf:
          - type: number
          - type: 'null'
          title: Confidence
          description: calibrated probability (0-1) that the box holds this object at IoU >= 0.5, fitted
            with the model on synthetic scenes; null when the model has no detection calibration
        rotation:
          $ref: '#/components/schemas/Rotation'
        translation_mm:
          anyOf:
          - items:
              type: number
            type: array
          - type: 'null'
          title: Translation Mm
          description: object origin in camera coordinates; needs K
        pose_source:
          type: string
          enum:
          - correspondences
          - templates
          - refined
          title: Pose Source
          description: 'what the pose was solved from: ''correspondences'' (the best templates'' patches
            paired with the query''s and lifted to 3D with the templates'' depth, then PnP: the rotation,
            and with K the translation; setting pose_from) or ''templates'' (the templates'' refined rotation,
            and with K the translation from the box''s size and centre: where too few patch pairs agreed,
            or pose_from is box) or ''refined'' (one of those, then refined by render-and-compare against
            the mesh: refinement)'
        template_index:
          type: integer
          title: Template Index
          description: the best-matching template; the rotation is its pose refined towards its best-scoring
            neighbours (setting refine_candidates; 0 returns the template's pose as is)
      type: object
      required:
      - object_id
      - object_name
      - bbox
      - score
      - proposal
      - confidence
      - rotation
      - translation_mm
      - pose_source
      - template_index
      title: Detection
    ErrorBody:
      properties:
        code:
          type: string
          title: Code
          description: stable machine-readable error code, e.g. invalid_bbox
        message:
          type: string
          title: Message
      type: object
      required:
      - code
      - message
      title: ErrorBody
    ErrorResponse:
      properties:
        error:
          $ref: '#/components/schemas/ErrorBody'
      type: object
      required:
      - error
      title: ErrorResponse
    Health:
      properties:
        status:
          type: string
          const: ok
          title: Status
      type: object
      required:
      - status
      title: Health
    MeshInfo:
      properties:
        units:
          type: string
          enum:
          - mm
          - cm
          - m
          title: Units
          description: the file's units, given or inferred
        units_inferred:
          type: boolean
          title: Units Inferred
          description: true when units were not given and were inferred from the size
        extent_mm:
          items:
            type: number
          type: array
          title: Extent Mm
          description: axis-aligned size (x, y, z) in millimetres
        diameter_mm:
          type: number
          title: Diameter Mm
          description: largest distance between two vertices, millimetres
        faces:
          type: integer
          title: Faces
        vertices:
          type: integer
          title: Vertices
        appearance:
          type: string
          enum:
          - texture
          - vertex_colors
          - uniform
          title: Appearance
          description: what the templates are coloured by; uniform = one colour (grey when the mesh brought
            none)
      type: object
      required:
      - units
      - units_inferred
      - extent_mm
      - diameter_mm
      - faces
      - vertices
      - appearance
      title: MeshInfo
      description: What the service understood of the uploaded mesh.
    ModelInfo:
      properties:
        name:
          type: string
          title: Name
        hash:
          type: string
          title: Hash
      type: object
      required:
      - name
      - hash
      title: ModelInfo
    ObjectCreated:
      properties:
        id:
          type: string
          title: Id
        job:
          type: string
          title: Job
        status:
          type: string
          title: Status
        mesh:
          anyOf:
          - $ref: '#/components/schemas/MeshInfo'
          - type: 'null'
        warnings:
          items:
            type: string
          type: array
          title: Warnings
          description: what to know before relying on the templates
      type: object
      required:
      - id
      - job
      - status
      title: ObjectCreated
    ObjectInfo:
      properties:
        id:
          type: string
          title: Id
        name:
          type: string
          title: Name
        status:
          type: string
          enum:
          - queued
          - rendering
          - embedding
          - ready
          - failed
          - stale
          title: Status
        reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Reason
          description: why the object failed or is stale
        progress:
          type: number
          maximum: 1.0
          minimum: 0.0
          title: Progress
        template_count:
          type: integer
          title: Template Count
        views:
          type: string
          title: Views
        inplane_step_deg:
          type: number
          title: Inplane Step Deg
        units:
          anyOf:
          - type: string
          - type: 'null'
          title: Units
          description: the mesh file's units, given or inferred (mesh.units_inferred says which); null
            only for objects registered before this was recorded
        mesh:
          anyOf:
          - $ref: '#/components/schemas/MeshInfo'
          - type: 'null'
          description: what the service understood of the mesh
        warnings:
          items:
            type: string
          type: array
          title: Warnings
          description: what to know before relying on the templates
        job:
          anyOf:
          - type: string
          - type: 'null'
          title: Job
        created_at:
          type: number
          title: Created At
        updated_at:
          type: number
          title: Updated At
      type: object
      required:
      - id
      - name
      - status
      - reason
      - progress
      - template_count
      - views
      - inplane_step_deg
      - units
      - job
      - created_at
      - updated_at
      title: ObjectInfo
    ObjectList:
      properties:
        objects:
          items:
            $ref: '#/components/schemas/ObjectInfo'
          type: array
          title: Objects
      type: object
      required:
      - objects
      title: ObjectList
    PoseCandidate:
      properties:
        object_id:
          type: string
          title: Object Id
        object_name:
          type: string
          title: Object Name
        score:
          type: number
          title: Score
          description: the paper's masked patch score of the template (its scale differs by object and
            model; confidence is comparable)
        confidence:
          anyOf:
          - type: number
          - type: 'null'
          title: Confidence
          description: calibrated probability (0-1) that the object is right and the rotation within 15°,
            fitted with the model on synthetic renders; null when the model has no calibration
        rotation:
          $ref: '#/components/schemas/Rotation'
        translation_mm:
          anyOf:
          - items:
              type: number
            type: array
          - type: 'null'
          title: Translation Mm
          description: object origin in camera coordinates; needs K and bbox
        pose_source:
          type: string
          enum:
          - correspondences
          - templates
          - refined
          title: Pose Source
          description: 'what the pose was solved from: ''correspondences'' (the best templates'' patches
            paired with the query''s and lifted to 3D with the templates'' depth, then PnP: the rotation,
            and with K the translation; setting pose_from) or ''templates'' (the templates'' refined rotation,
            and with K the translation from the box''s size and centre: where too few patch pairs agreed,
            or pose_from is box) or ''refined'' (one of those, then refined by render-and-compare against
            the mesh: refinement)'
        template_index:
          type: integer
          title: Template Index
          description: the best-matching template; the rotation is its pose refined towards its best-scoring
            neighbours (setting refine_candidates; 0 returns the template's pose as is)
        refinement:
          anyOf:
          - $ref: '#/components/schemas/Refinement'
          - type: 'null'
          description: the refinement's outcome; null when it was not asked for
      type: object
      required:
      - object_id
      - object_name
      - score
      - confidence
      - rotation
      - translation_mm
      - pose_source
      - template_index
      title: PoseCandidate
    PoseResponse:
      properties:
        object_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Object Id
          description: the answer's object; null when no candidate reached min_confidence (no match)
        object_name:
          anyOf:
          - type: string
          - type: 'null'
          title: Object Name
          description: its name; null when no candidate reached min_confidence (no match)
        score:
          anyOf:
          - type: number
          - type: 'null'
          title: Score
          description: the answer's template score; null when no candidate reached min_confidence (no
            match)
        confidence:
          anyOf:
          - type: number
          - type: 'null'
          title: Confidence
          description: calibrated probability (0-1) that the object is right and the rotation within 15°,
            fitted with the model on synthetic renders; null when the model has no calibration; null when
            no candidate reached min_confidence (no match)
        rotation:
          anyOf:
          - $ref: '#/components/schemas/Rotation'
          - type: 'null'
          description: the answer's rotation; null when no candidate reached min_confidence (no match)
        translation_mm:
          anyOf:
          - items:
              type: number
            type: array
          - type: 'null'
          title: Translation Mm
          description: object origin in camera coordinates; needs K and bbox; null when no candidate reached
            min_confidence (no match)
        pose_source:
          anyOf:
          - type: string
            enum:
            - correspondences
            - templates
            - refined
          - type: 'null'
          title: Pose Source
          description: 'what the pose was solved from: ''correspondences'' (the best templates'' patches
            paired with the query''s and lifted to 3D with the templates'' depth, then PnP: the rotation,
            and with K the translation; setting pose_from) or ''templates'' (the templates'' refined rotation,
            and with K the translation from the box''s size and centre: where too few patch pairs agreed,
            or pose_from is box) or ''refined'' (one of those, then refined by render-and-compare against
            the mesh: refinement); null when no candidate reached min_confidence (no match)'
        template_index:
          anyOf:
          - type: integer
          - type: 'null'
          title: Template Index
          description: the best-matching template; the rotation is its pose refined towards its best-scoring
            neighbours (setting refine_candidates; 0 returns the template's pose as is); null when no
            candidate reached min_confidence (no match)
        refinement:
          anyOf:
          - $ref: '#/components/schemas/Refinement'
          - type: 'null'
          description: the answer's refinement outcome; null when it was not asked for; null when no candidate
            reached min_confidence (no match)
        min_confidence:
          type: number
          title: Min Confidence
          description: 'the threshold applied: the request''s, else the server''s default (0 when the
            model has no calibration)'
        boxes_tried:
          type: integer
          title: Boxes Tried
          description: 'crops the box search matched: 1 is the box as given only (the first answer was
            confident enough, or box_search was false)'
        candidates:
          items:
            $ref: '#/components/schemas/PoseCandidate'
          type: array
          title: Candidates
          description: top-k, best score first; candidates[0] is the answer unless it is below min_confidence
        model:
          $ref: '#/components/schemas/ModelInfo'
        timing_ms:
          additionalProperties:
            type: number
          type: object
          title: Timing Ms
      type: object
      required:
      - object_id
      - object_name
      - score
      - confidence
      - rotation
      - translation_mm
      - pose_source
      - template_index
      - min_confidence
      - boxes_tried
      - candidates
      - model
      - timing_ms
      title: PoseResponse
      description: 'The answer is candidates[0] when its confidence reaches min_confidence; otherwise
        every answer field

        is null (an explicit "none of my objects") and the candidates are still listed.'
    Readiness:
      properties:
        ready:
          type: boolean
          title: Ready
        objects_loaded:
          type: integer
          title: Objects Loaded
        objects_failed:
          type: integer
          title: Objects Failed
        model:
          anyOf:
          - $ref: '#/components/schemas/ModelInfo'
          - type: 'null'
        reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Reason
        ort_providers:
          anyOf:
          - items:
              type: string
            type: array
          - type: 'null'
          title: Ort Providers
          description: the ONNX Runtime execution providers the feature model runs on, preferred first
            (POSEBANK_ORT_PROVIDERS)
      type: object
      required:
      - ready
      - objects_loaded
      - objects_failed
      - model
      - reason
      title: Readiness
    Refinement:
      properties:
        status:
          type: string
          enum:
          - refined
          - kept
          - skipped
          title: Status
          description: 'refined: the pose is the refinement''s (pose_source ''refined''); kept: the coarse
            pose was kept (reason says why); skipped: refinement did not run for this candidate (reason)'
        reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Reason
          description: 'why the coarse pose was kept or refinement skipped: behind_camera, out_of_frame,
            degenerate_pose, too_few_pairs, moved_too_far, not_better; no_intrinsics, no_mesh, not_a_hypothesis'
        coarse_pose_source:
          anyOf:
          - type: string
            enum:
            - correspondences
            - templates
          - type: 'null'
          title: Coarse Pose Source
          description: what the pose it started from was solved from
        passes:
          anyOf:
          - type: integer
          - type: 'null'
          title: Passes
          description: render-and-compare passes run
        inliers:
          anyOf:
          - type: integer
          - type: 'null'
          title: Inliers
          description: the last pass's PnP inliers
        pairs:
          anyOf:
          - type: integer
          - type: 'null'
          title: Pairs
          description: the last pass's pixel pairs
        agreement:
          anyOf:
          - type: number
          - type: 'null'
          title: Agreement
          description: how well the refined pose's render matches the image (normalised gradient correlation,
            -1..1)
        agreement_before:
          anyOf:
          - type: number
          - type: 'null'
          title: Agreement Before
          description: the same for the coarse pose
      type: object
      required:
      - status
      title: Refinement
      description: What the render-and-compare refinement did to a candidate's pose (request field refine).
    Rotation:
      properties:
        matrix:
          items:
            items:
              type: number
            type: array
          type: array
          title: Matrix
          description: 3×3 row-major object→camera rotation, OpenCV axes
        quaternion:
          items:
            type: number
          type: array
          title: Quaternion
          description: (w, x, y, z), w >= 0
        frame:
          type: string
          enum:
          - camera
          - crop
          title: Frame
          description: '''camera'' when K was given (corrected for the off-axis crop), else ''crop'''
      type: object
      required:
      - matrix
      - quaternion
      - frame
      title: Rotation
  securitySchemes:
    ApiKey:
      type: apiKey
      description: Settings.api_key (only enforced when set)
      in: header
      name: X-API-Key
    AdminToken:
      type: http
      description: Settings.admin_token
      scheme: bearer
