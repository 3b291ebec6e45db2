# SDVAE batch export as an Open Job Description job (what AWS Deadline Cloud runs): the frame range is split into
# chunk tasks (TASK_CHUNKING, a CHUNK[INT] frame parameter, contiguous chunks "1-16", "17-32", ...), each running
# `python -m sdvae_addon export --blend ... --frames CHUNK --out ...`. Chunks write disjoint files into one output
# folder; a rerun skips what verifies (OUT/manifest/), so a requeued task resumes.
#   openjd check farm/openjd/sdvae-export/template.yaml
#   openjd run farm/openjd/sdvae-export/template.yaml -p BlendFile=/abs/scene.blend -p OutputDir=/abs/out ...
#   deadline bundle submit farm/openjd/sdvae-export -p BlendFile=... (Deadline Cloud; see README)
specificationVersion: jobtemplate-2023-09
extensions:
  - TASK_CHUNKING
name: SDVAE batch export
description: Export each frame's SDVAE detail maps, normal maps, detailed meshes and renders of a .blend.
parameterDefinitions:
  # Names follow deadline-cloud-for-blender's templates (BlenderFile, Frames, OutputDir, RenderScene).
  - name: BlenderFile
    type: PATH
    objectType: FILE
    dataFlow: IN
    default: scene.blend  # relative PATH defaults resolve against the bundle folder (Deadline Cloud)
    description: The saved .blend with SDVAE faces.
    userInterface:
      control: CHOOSE_INPUT_FILE
      label: Blender File
      fileFilters:
        - label: Blender Files
          patterns: ["*.blend"]
  - name: OutputDir
    type: PATH
    objectType: DIRECTORY
    dataFlow: OUT
    default: output
    description: Folder of the outputs (maps/, mesh/, render/, manifest/, summaries/).
    userInterface:
      control: CHOOSE_DIRECTORY
      label: Output Folder
  - name: Frames
    type: STRING
    default: "1-48"
    description: Frames to export, A-B inclusive.
  - name: ChunkSize
    type: INT
    default: 16
    minValue: 1
    description: Frames per task (one Blender process opens the file once per chunk).
  - name: What
    type: STRING
    default: maps,normals
    description: Comma-separated outputs (maps, normals, wrinkle-set, mesh, render).
  - name: MeshFormat
    type: STRING
    default: obj
    allowedValues: [obj, abc, usd]
  - name: RenderScene
    type: STRING
    default: ""
    description: Scene to export (empty = the file's active scene).
  - name: SdvaeRoot
    type: PATH
    objectType: DIRECTORY
    dataFlow: NONE
    description: >-
      The SDVAE checkout on the workers (its sdvae_addon package and scripts/farm_export.py); no default, as OpenJD
      forbids relative defaults that walk up out of the bundle.
  - name: Python
    type: STRING
    default: python3
    description: A Python 3.11 with the pinned requirements (bpy 5.0.1 or 4.5.18); ignored when Blender is set.
  - name: Blender
    type: STRING
    default: ""
    description: A Blender binary with the extension installed (runs blender -b FILE --python farm_export.py).
steps:
  - name: Export
    parameterSpace:
      taskParameterDefinitions:
        - name: Frame
          type: CHUNK[INT]
          range: "{{Param.Frames}}"
          chunks:
            defaultTaskCount: "{{Param.ChunkSize}}"
            rangeConstraint: CONTIGUOUS
    script:
      actions:
        onRun:
          command: bash
          args: ["{{Task.File.Run}}"]
          timeout: 86400
      embeddedFiles:
        - name: Run
          type: TEXT
          data: |
            set -euo pipefail
            ARGS=(--blend "{{Param.BlenderFile}}" --frames "{{Task.Param.Frame}}" --out "{{Param.OutputDir}}"
                  --what "{{Param.What}}" --mesh-format "{{Param.MeshFormat}}")
            if [ -n "{{Param.RenderScene}}" ]; then ARGS+=(--scene "{{Param.RenderScene}}"); fi
            if [ -n "{{Param.Blender}}" ]; then
              exec "{{Param.Blender}}" -b --python-exit-code 2 --python "{{Param.SdvaeRoot}}/scripts/farm_export.py" -- "${ARGS[@]}"
            fi
            cd "{{Param.SdvaeRoot}}"
            exec "{{Param.Python}}" -m sdvae_addon export "${ARGS[@]}"
