-- wrk script: POST the multipart body prepared by `python -m service.bench` to /v1/fits.
local f = assert(io.open(os.getenv("FACEFIT_BENCH_BODY"), "rb"))
wrk.method = "POST"
wrk.body = f:read("*all")
f:close()
wrk.headers["Content-Type"] = "multipart/form-data; boundary=" .. os.getenv("FACEFIT_BENCH_BOUNDARY")
