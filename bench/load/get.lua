-- wrk script: GET with FACEFIT_BENCH_DELAY_MS of pause per connection after each answer.
local pause = tonumber(os.getenv("FACEFIT_BENCH_DELAY_MS") or "0")
function delay()
  return pause
end
