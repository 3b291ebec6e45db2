# SDVAE batch scan fitting as an Open Job Description job (what AWS Deadline Cloud runs): one task per scan of a
# folder, the task parameter Index (INT) being the scan's position in the folder's name-sorted scan files, each task
# running `python -m sdvae_addon fit-scan --folder ... --index I --out ...` into OUT/<stem>/. A rerun skips a scan
# whose OUT/<stem>/fit_done.json verifies, so a requeued task resumes. `fit-scan --folder DIR --list` prints
# each input's index and the Indices value to submit (0-(N-1) for N scans).
#   openjd check farm/openjd/sdvae-fit-scans/template.yaml
#   openjd run farm/openjd/sdvae-fit-scans/template.yaml -p ScanFolder=/abs/scans -p OutputDir=/abs/out \
#       -p Indices=0-9 -p SdvaeRoot=$PWD -p Python=$PWD/.venv/bin/python
#   deadline bundle submit farm/openjd/sdvae-fit-scans -p ScanFolder=... -p Indices=0-9 ... (Deadline Cloud; see README)
specificationVersion: jobtemplate-2023-09
name: SDVAE batch scan fit
description: Fit the face model and SDVAE to every 3D scan of a folder, one task per scan.
parameterDefinitions:
  - name: ScanFolder
    type: PATH
    objectType: DIRECTORY
    dataFlow: IN
    default: scans  # relative PATH defaults resolve against the bundle folder (Deadline Cloud)
    description: >-
      Folder of scans (.obj .ply .stl .glb .gltf .off; optional <stem>.landmarks.json/.txt/.npy beside each).
    userInterface:
      control: CHOOSE_DIRECTORY
      label: Scan Folder
  - name: OutputDir
    type: PATH
    objectType: DIRECTORY
    dataFlow: OUT
    default: output
    description: Folder of the fits (OUT/<stem>/ per scan, OUT/summaries/).
    userInterface:
      control: CHOOSE_DIRECTORY
      label: Output Folder
  - name: Indices
    type: STRING
    default: "0-9"
    description: >-
      Scans to fit, as indices into the folder's name-sorted scan files: 0-(N-1) for a folder of N scans, or a part
      of it (e.g. 10-19), or a list (0,3,7).
  - name: Units
    type: STRING
    default: auto
    allowedValues: [auto, mm, cm, m, face]
    description: The scans' length unit (auto guesses it per scan).
  - name: Iterations
    type: INT
    default: 0
    minValue: 0
    description: LBFGS iterations per stage (0 = the built-in default).
  - name: Checkpoint
    type: STRING
    default: default
    description: Detail model (a shipped name, a .safetensors or a run folder on the workers).
  - name: SdvaeRoot
    type: PATH
    objectType: DIRECTORY
    dataFlow: NONE
    description: >-
      The SDVAE checkout on the workers (its sdvae_addon package); no default, as OpenJD forbids relative defaults
      that walk up out of the bundle.
  - name: Python
    type: STRING
    default: python3
    description: A Python 3.11 with the pinned requirements.
steps:
  - name: FitScans
    parameterSpace:
      taskParameterDefinitions:
        - name: Index
          type: INT
          range: "{{Param.Indices}}"
    script:
      actions:
        onRun:
          command: bash
          args: ["{{Task.File.Run}}"]
          timeout: 7200
      embeddedFiles:
        - name: Run
          type: TEXT
          data: |
            set -euo pipefail
            ARGS=(--folder "{{Param.ScanFolder}}" --index "{{Task.Param.Index}}" --out "{{Param.OutputDir}}"
                  --units "{{Param.Units}}" --checkpoint "{{Param.Checkpoint}}")
            if [ "{{Param.Iterations}}" -gt 0 ]; then ARGS+=(--iterations "{{Param.Iterations}}"); fi
            cd "{{Param.SdvaeRoot}}"
            exec "{{Param.Python}}" -m sdvae_addon fit-scan "${ARGS[@]}"
